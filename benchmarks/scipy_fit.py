"""The script a user would write instead of ``brdffit fit``: read the CSV, fit cook_torrance with scipy, write JSON.

The baseline of ``benchmarks/cold_start.py`` (about 30 lines, as the issue describes it).
"""
import json
import sys

import numpy as np
from scipy.optimize import least_squares

lines = [line for line in open(sys.argv[1]) if not line.startswith("#")]
d = np.genfromtxt(lines, delimiter=",", names=True)
ti, pi_, to, po = (np.radians(d[k]) for k in ("theta_i", "phi_i", "theta_o", "phi_o"))
y = np.stack([d["r"], d["g"], d["b"]], 1)
s = np.stack([d["sigma_r"], d["sigma_g"], d["sigma_b"]], 1)


def dirs(t, p):
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], 1)


wi, wo = dirs(ti, pi_), dirs(to, po)
h = wi + wo
h /= np.linalg.norm(h, axis=1, keepdims=True)
nh, ni, no, hv = h[:, 2], wi[:, 2], wo[:, 2], np.sum(h * wo, 1)


def model(x):
    kd, f0, r = x[0:3], x[3:6], x[6]
    a = r * r
    D = a**2 / (np.pi * (nh**2 * (a**2 - 1) + 1) ** 2)
    k = (r + 1) ** 2 / 8
    G = ni / (ni * (1 - k) + k) * no / (no * (1 - k) + k)
    F = f0 + (1 - f0) * (1 - hv[:, None]) ** 5
    return kd / np.pi + (D * G / (4 * ni * no))[:, None] * F


res = least_squares(lambda x: ((model(x) - y) / s).ravel(), [0.5] * 3 + [0.04] * 3 + [0.5],
                    bounds=([0] * 6 + [1e-4], [1] * 6 + [1]))
json.dump({"model": "cook_torrance", "x": res.x.tolist(), "cost": res.cost}, open(sys.argv[2], "w"))
