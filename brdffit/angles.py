"""Angles <-> directions, and the in-plane selector: the one numpy implementation every module uses.

Conventions (those of :mod:`brdffit.geometry`): local frame with normal z,
tangent x, bitangent y; theta from the normal, phi from the tangent, radians.
Polar angles are computed with ``atan2``, which stays accurate near the
normal where ``arccos`` loses half the digits.  numpy only, no JAX: readers
and writers use it without loading JAX.
"""

from __future__ import annotations

import numpy as np

#: |wi x wo|_z below which a pair counts as lying in the plane of incidence (unit vectors: ~0.06 deg)
INPLANE_TOL = 1e-3


def to_dirs(theta, phi) -> np.ndarray:
    """Unit vectors (..., 3) from polar angle ``theta`` and azimuth ``phi`` (radians)."""
    theta, phi = np.asarray(theta, np.float64), np.asarray(phi, np.float64)
    st = np.sin(theta)
    return np.stack(np.broadcast_arrays(st * np.cos(phi), st * np.sin(phi), np.cos(theta)), axis=-1)


def to_angles(w) -> tuple[np.ndarray, np.ndarray]:
    """(theta, phi) in radians of directions (..., 3); theta by atan2, accurate near the normal too."""
    w = np.asarray(w, np.float64)
    return np.arctan2(np.hypot(w[..., 0], w[..., 1]), w[..., 2]), np.arctan2(w[..., 1], w[..., 0])


def inplane(wi, wo, tol: float = INPLANE_TOL) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs in the plane of incidence: (mask, theta_i in degrees, signed theta_o in degrees).

    The signed theta_o is positive on the specular side (the viewer opposite
    the light, phi_o = phi_i + 180) and negative on the light's side, the
    convention of in-plane gonioreflectometer scans.
    """
    wi, wo = np.asarray(wi, np.float64), np.asarray(wo, np.float64)
    keep = np.abs(wi[:, 0] * wo[:, 1] - wi[:, 1] * wo[:, 0]) < tol
    ti, _ = to_angles(wi)
    to, _ = to_angles(wo)
    same_side = wi[:, 0] * wo[:, 0] + wi[:, 1] * wo[:, 1] > 0
    off_normal = (np.hypot(wo[:, 0], wo[:, 1]) > 1e-9) & (np.hypot(wi[:, 0], wi[:, 1]) > 1e-9)
    signed = np.where(same_side & off_normal, -to, to)
    return keep, np.degrees(ti), np.degrees(signed)
