"""Batches: fit_batch against a loop of single fits and a loop of the scipy baseline, and the curve per set.

    python benchmarks/batch_speed.py [--sets 100] [--n 2500] [--curve 1,10,100,1000,10000] [-o DIR]

1. ``--sets`` cook_torrance materials (random truths) of ``--n`` samples x 3 channels, warm (every compiled
   function used once first): ``fitting.fit_batch`` of all of them, a Python loop of ``fitting.fit``, and a
   loop of ``scipy.optimize.least_squares`` on the numpy formula (``brdffit.bench``), from the same defaults;
   the parameters of the batch and of the single fits must agree to 1e-6.
2. The curve: seconds per set against the number of sets in one ``fit_batch`` call, 1 to 10,000 (smaller
   data, 300 samples x 3 channels, so that 10,000 sets fit in memory and time), written as DIR/batch_curve.csv
   and DIR/batch_curve.png.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def materials(k: int, n: int, seed: int = 0):
    from brdffit import synth

    rng = np.random.default_rng(seed)
    out = []
    for i in range(k):
        truth = {"kd": list(rng.uniform(0.05, 0.8, 3)), "f0": list(rng.uniform(0.02, 0.1, 3)),
                 "roughness": float(rng.uniform(0.2, 0.8))}
        out.append(synth.generate("cook_torrance", truth, "hemisphere", seed=seed * 100_000 + i, n=n,
                                  noise=synth.Instrument(gain=0.01, floor=1e-4))[0])
    return out


def compare(sets, repeat: int = 3) -> dict:
    from scipy.optimize import least_squares

    from brdffit import fitting
    from brdffit.bench import numpy_cook_torrance

    x0 = np.array([0.5, 0.5, 0.5, 0.04, 0.04, 0.04, 0.5])
    lo, hi = np.zeros(7), np.ones(7)
    lo[6] = 1e-4

    def res(x, s):
        return ((numpy_cook_torrance(x, s.wi, s.wo) - s.values) / s.sigma).ravel()

    def scipy_one(s):
        return least_squares(res, x0, args=(s,), bounds=(lo, hi), method="trf").x

    fitting.fit_batch(sets, "cook_torrance", progress=False)
    [fitting.fit(s, "cook_torrance") for s in sets[:5]]
    times = {"batch": [], "loop": [], "scipy": []}
    for _ in range(repeat):
        t0 = time.perf_counter()
        batch = fitting.fit_batch(sets, "cook_torrance", progress=False)
        times["batch"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        single = [fitting.fit(s, "cook_torrance") for s in sets]
        times["loop"].append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    base = [scipy_one(s) for s in sets]
    times["scipy"].append(time.perf_counter() - t0)
    diff = max(float(np.max(np.abs(b.x - s.x) / np.maximum(np.abs(s.x), 1e-3))) for b, s in zip(batch, single))
    # scipy from the defaults can stop in a false minimum: compare parameters where it reached our cost
    cost = [(float(res(b.x, s) @ res(b.x, s)), float(res(x, s) @ res(x, s))) for b, x, s in zip(batch, base, sets)]
    worse = [i for i, (ours, theirs) in enumerate(cost) if theirs > ours * (1 + 1e-6)]
    better = [i for i, (ours, theirs) in enumerate(cost) if ours > theirs * (1 + 1e-6)]
    same = [i for i in range(len(sets)) if i not in worse and i not in better]
    base_diff = max((float(np.max(np.abs(batch[i].x - base[i]) / np.maximum(np.abs(base[i]), 1e-3)))
                     for i in same), default=float("nan"))
    t = {k: min(v) for k, v in times.items()}
    return {"sets": len(sets), **{f"{k}_s": v for k, v in t.items()}, "loop_over_batch": t["loop"] / t["batch"],
            "scipy_over_batch": t["scipy"] / t["batch"], "max_rel_diff_single": diff, "max_rel_diff_scipy": base_diff,
            "scipy_worse": len(worse), "scipy_better": len(better)}


class _Timed:
    """A batch's compiled, mapped function whose calls are waited for and timed (``spent``: seconds in them)."""

    def __init__(self, fn, spent: list):
        self._fn, self._spent = fn, spent

    def __call__(self, *args):
        import jax

        t0 = time.perf_counter()
        out = jax.block_until_ready(self._fn(*args))
        self._spent[0] += time.perf_counter() - t0
        return out

    def __getattr__(self, name):
        return getattr(self._fn, name)


def ceiling(sets, loop_s: float, repeat: int = 3) -> dict:
    """What bounds the batch against the loop of single fits on this machine: the batch on one thread, its
    compiled calls timed (waited for) apart from its host work.  A batch on ``cores`` cores takes at least its
    compiled work per set over ``cores`` (perfect scaling, no host work at all), so the loop over the batch is at
    most ``loop per set / (compiled per set / cores)``."""
    from brdffit import fitting
    from brdffit.fitting import batch

    spent = [0.0]
    real, env = batch._batched, os.environ.get("BRDFFIT_THREADS")
    cores = batch.threads()
    os.environ["BRDFFIT_THREADS"] = "1"
    batch._batched = lambda *a: _Timed(real(*a), spent)
    try:
        fitting.fit_batch(sets, "cook_torrance", progress=False)
        best = None
        for _ in range(repeat):
            spent[0] = 0.0
            t0 = time.perf_counter()
            fitting.fit_batch(sets, "cook_torrance", progress=False)
            run = (time.perf_counter() - t0, spent[0])
            best = run if best is None or run[0] < best[0] else best
    finally:
        batch._batched = real
        if env is None:
            os.environ.pop("BRDFFIT_THREADS", None)
        else:
            os.environ["BRDFFIT_THREADS"] = env
    k = len(sets)
    compiled = best[1] / k
    return {"cores": cores, "one_thread_ms": 1e3 * best[0] / k, "compiled_ms": 1e3 * compiled,
            "host_ms": 1e3 * (best[0] - best[1]) / k, "loop_ms": 1e3 * loop_s / k,
            "most_over_loop": (loop_s / k) / (compiled / cores)}


def curve(sizes, n: int, out: str | None) -> list[dict]:
    from brdffit import fitting

    pool = materials(max(sizes), n, seed=7)
    fitting.fit_batch(pool[:128], "cook_torrance", progress=False, chunk=128, fixed_chunk=True)
    fitting.fit_batch(pool[:1], "cook_torrance", progress=False, chunk=1)
    rows = []
    for k in sizes:
        chunk = min(k, 128)
        if k <= 128:  # each chunk size compiles once: time the warm call
            fitting.fit_batch(pool[:k], "cook_torrance", progress=False, chunk=chunk)
        t0 = time.perf_counter()
        fitting.fit_batch(pool[:k], "cook_torrance", progress=False, chunk=chunk)
        dt = time.perf_counter() - t0
        rows.append({"sets": k, "chunk": chunk, "seconds": dt, "ms_per_set": 1e3 * dt / k})
        print(f"  {k:>6} sets (chunk {chunk:>3}): {dt:8.2f} s, {1e3 * dt / k:7.2f} ms per set", flush=True)
    if out:
        os.makedirs(out, exist_ok=True)
        with open(os.path.join(out, "batch_curve.csv"), "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5.5, 3.5))
        ax.loglog([r["sets"] for r in rows], [r["ms_per_set"] for r in rows], "o-")
        ax.set_xlabel("sets in one fit_batch call")
        ax.set_ylabel("ms per set")
        ax.set_title(f"cook_torrance, {n} samples x 3 channels, warm", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        fig.savefig(os.path.join(out, "batch_curve.png"), dpi=110)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", type=int, default=100)
    ap.add_argument("--n", type=int, default=2500)
    ap.add_argument("--curve", default="1,10,100,1000,10000")
    ap.add_argument("--curve-n", type=int, default=300)
    ap.add_argument("-o", "--output", help="folder for the curve's CSV and plot")
    args = ap.parse_args(argv)
    sets = materials(args.sets, args.n)
    r = compare(sets)
    print(f"{r['sets']} cook_torrance sets x {args.n} samples x 3 channels, warm, best of 3:")
    print(f"  fit_batch        {r['batch_s']:8.3f} s")
    print(f"  loop of fit      {r['loop_s']:8.3f} s   ({r['loop_over_batch']:.1f}x the batch)")
    print(f"  loop of scipy    {r['scipy_s']:8.3f} s   ({r['scipy_over_batch']:.1f}x the batch)")
    print(f"  largest relative difference of the batch from single fits {r['max_rel_diff_single']:.1e}, "
          f"from scipy {r['max_rel_diff_scipy']:.1e} where scipy reached the same cost "
          f"({r['sets'] - r['scipy_worse'] - r['scipy_better']} sets; scipy stopped at a higher cost on "
          f"{r['scipy_worse']}, a lower one on {r['scipy_better']})")
    c = ceiling(sets, r["loop_s"])
    print(f"  the batch on one thread: {c['one_thread_ms']:.2f} ms per set, {c['compiled_ms']:.2f} ms of it in its "
          f"compiled calls, {c['host_ms']:.2f} ms on the host; the loop {c['loop_ms']:.2f} ms per fit.  On "
          f"{c['cores']} cores a batch is at most {c['most_over_loop']:.1f}x the loop (its compiled work alone, "
          f"split perfectly)")
    if args.curve:
        print("curve:")
        curve([int(k) for k in args.curve.split(",")], args.curve_n, args.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
