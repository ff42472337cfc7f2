"""Evidence for the default loss: parameter error of each loss on synthetic data of known truth.

Usage: .venv/bin/python benchmarks/loss_choice.py [--sets 10]

Materials: cook_torrance (red plastic) and ggx (brushed metal) on the gonio geometry, gain noise 2% plus a
small floor, with and without 2% outliers.  For each loss: the median over data sets of the largest
parameter error relative to the truth, and the median warm fit time.  Prints a markdown table.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

CASES = {
    "cook_torrance": {"kd": [0.6, 0.08, 0.05], "f0": [0.04, 0.04, 0.04], "roughness": 0.45},
    "ggx": {"kd": 0.03, "f0": 0.9, "alpha_x": 0.1, "alpha_y": 0.35},
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sets", type=int, default=10)
    args = ap.parse_args()

    import brdffit
    from brdffit import fitting, synth

    print("| model | outliers | loss | median max rel. param error | median warm fit ms |")
    print("|---|---|---|---|---|")
    for model, truth in CASES.items():
        m = brdffit.get_model(model)
        n_ch = 3 if any(isinstance(v, list) for v in truth.values()) else 1
        want = brdffit.Layout(m, n_ch).flatten({k: np.broadcast_to(np.asarray(v, float), (n_ch,))
                                                if m.spec(k).per_channel else v for k, v in truth.items()})
        for outliers in (0.0, 0.02):
            sets = [synth.generate(model, truth, "gonio", seed=100 + i,
                                   noise=synth.Instrument(gain=0.02, floor=1e-3, outliers=outliers))[0]
                    for i in range(args.sets)]
            for loss in fitting.LOSSES:
                errs, times = [], []
                fitting.fit(sets[0], model, loss=loss)  # compile
                for s in sets:
                    t0 = time.perf_counter()
                    r = fitting.fit(s, model, loss=loss)
                    times.append(time.perf_counter() - t0)
                    rel = np.abs(r.x - want) / np.maximum(np.abs(want), 0.02)
                    errs.append(rel.max())
                print(f"| {model} | {outliers:.0%} | {loss} | {np.median(errs):.4f} | {1e3 * np.median(times):.1f} |")


if __name__ == "__main__":
    main()
