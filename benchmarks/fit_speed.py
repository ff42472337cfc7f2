"""Warm fit time of cook_torrance on 10,000 samples x 3 channels, against scipy on a plain numpy model.

Usage: .venv/bin/python benchmarks/fit_speed.py [--n 10000] [--repeat 10]

The baseline is what a user would otherwise write: ``scipy.optimize.least_squares`` (trf, finite-difference
Jacobian) on a numpy implementation of the same formula, same data, same start, in the same process.
Prints wall times (median of repeats), the ratio to the baseline, and the parameter error of each.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--repeat", type=int, default=10)
    args = ap.parse_args()

    from scipy.optimize import least_squares

    import brdffit
    from brdffit import fitting, synth
    from brdffit.bench import numpy_cook_torrance

    truth = {"kd": [0.5, 0.2, 0.1], "f0": [0.04, 0.05, 0.06], "roughness": 0.3}
    s, _ = synth.generate("cook_torrance", truth, "hemisphere", seed=0, noise=synth.Instrument(gain=0.01), n=args.n)
    want = brdffit.Layout(brdffit.get_model("cook_torrance"), 3).flatten(
        {k: np.asarray(v, float) for k, v in truth.items()})
    x0 = np.array([0.3, 0.3, 0.3, 0.1, 0.1, 0.1, 0.5])
    lo, hi = np.zeros(7), np.ones(7)
    lo[6] = 1e-4

    def base():
        res = least_squares(lambda x: ((numpy_cook_torrance(x, s.wi, s.wo) - s.values) / s.sigma).ravel(), x0,
                            bounds=(lo, hi), method="trf")
        return res.x

    def ours(optimizer):
        return lambda: fitting.fit(s, "cook_torrance", optimizer=optimizer).x

    rows = []
    for name, fn in [("scipy+numpy (baseline)", base), ("brdffit auto (varpro)", ours("auto")),
                     ("brdffit lm", ours("lm")), ("brdffit scipy-trf (JAX jac)", ours("scipy-trf")),
                     ("brdffit optimistix-lm", ours("optimistix-lm"))]:
        t0 = time.perf_counter()
        x = fn()  # first call: compile
        first = time.perf_counter() - t0
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            x = fn()
            times.append(time.perf_counter() - t0)
        rows.append((name, first, float(np.median(times)), float(np.max(np.abs(x - want)))))
    base_t = rows[0][2]
    print(f"cook_torrance, {args.n} samples x 3 channels, median of {args.repeat} warm fits")
    print(f"{'method':<30} {'first call s':>12} {'warm ms':>10} {'vs baseline':>12} {'max |x - truth|':>16}")
    for name, first, t, err in rows:
        print(f"{name:<30} {first:>12.3f} {t * 1e3:>10.2f} {base_t / t:>11.1f}x {err:>16.2e}")


if __name__ == "__main__":
    main()
