"""Right by default: success rate and time of the default fit, and of the alternatives, over the sweep.

    python benchmarks/default_fit.py -o OUT [--k 10] [--full] [--before CHECKOUT]

For every model and sum of ``brdffit.sweep.models()``, ``--k`` seeded random
truths over the regime box (``brdffit.sweep``), data on the sweep's geometries
with 0.5-5% noise.  Each variant fits every case in a worker process of its own
(warm: each case is fitted twice and the second is timed):

``default``   the default fit (the global search of ``fitting/search.py``)
``single``    one data-driven start (``search_mode="guess"``), as before the search
``starts8``   that start plus an 8-start Halton design (``starts=8``)
``starts64``  the same with 64 starts (the blanket multi-start the issue rules out as a default)
``before``    the default fit of another checkout (``--before``, e.g. a git worktree of the last release)

A fit is right when its chi-square is no worse than the truth's (``sweep.judge``).
Writes OUT/cases.npz (the data), OUT/<variant>.json and OUT/summary.md, and prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
VARIANTS = {"default": {}, "single": {"search_mode": "guess"}, "starts8": {"search_mode": "guess", "starts": 8},
            "starts64": {"search_mode": "guess", "starts": 64}}


def make_cases(out: str, k: int, full: bool) -> list[dict]:
    sys.path.insert(0, ROOT)
    from brdffit import sweep

    rows, arrays = [], {}
    for model in sweep.models():
        for case in sweep.cases(model, k):
            s = sweep.make(case, small=not full)
            i = len(rows)
            arrays.update({f"{i}_wi": s.wi, f"{i}_wo": s.wo, f"{i}_y": s.values, f"{i}_sigma": s.sigma,
                           f"{i}_mask": s.mask})
            if s.weights is not None:
                arrays[f"{i}_weights"] = s.weights
            rows.append({"model": model, "truth": case.truth, "geometry": case.geometry, "noise": case.noise,
                         "seed": case.seed, "name": case.name})
    np.savez_compressed(os.path.join(out, "cases.npz"), **arrays)
    with open(os.path.join(out, "cases.json"), "w") as f:
        json.dump(rows, f)
    return rows


def worker(out: str, variant: str, options: dict) -> None:
    """Fit every case with ``options`` using whatever brdffit is first on sys.path."""
    import warnings

    warnings.simplefilter("ignore")
    from brdffit import fitting
    from brdffit.samples import SampleSet

    with open(os.path.join(out, "cases.json")) as f:
        rows = json.load(f)
    z = np.load(os.path.join(out, "cases.npz"))
    res = []
    last = None
    for i, row in enumerate(rows):
        if row["model"] != last:  # bound the process's compiled code (LLVM maps one region per kernel)
            import jax

            jax.clear_caches()
            for name in ("solve_fn", "summary_fn", "scan_fn", "_solver", "_jac_fn", "_scan_fn"):
                for mod in ("brdffit.fitting.solvers", "brdffit.fitting"):
                    f = getattr(sys.modules.get(mod), name, None)
                    if hasattr(f, "cache_clear"):
                        f.cache_clear()
            last = row["model"]
        s = SampleSet(z[f"{i}_wi"], z[f"{i}_wo"], z[f"{i}_y"], sigma=z[f"{i}_sigma"], mask=z[f"{i}_mask"],
                      weights=z[f"{i}_weights"] if f"{i}_weights" in z.files else None,
                      channels=("r", "g", "b"))
        try:
            fitting.fit(s, row["model"], **options)
            t0 = time.perf_counter()
            r = fitting.fit(s, row["model"], **options)
            dt = time.perf_counter() - t0
            res.append({"params": r.params, "seconds": dt, "converged": bool(r.converged),
                        "warnings": list(r.warnings)})
        except Exception as e:  # noqa: BLE001 - a variant that crashes is reported, not fatal
            res.append({"error": f"{type(e).__name__}: {e}"})
        print(f"\r{variant}: {i + 1}/{len(rows)}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    with open(os.path.join(out, f"{variant}.json"), "w") as f:
        json.dump(res, f)


def judge(out: str, variants: list[str]) -> str:
    sys.path.insert(0, ROOT)
    from brdffit import sweep
    from brdffit.samples import SampleSet

    with open(os.path.join(out, "cases.json")) as f:
        rows = json.load(f)
    z = np.load(os.path.join(out, "cases.npz"))
    table = {}
    for v in variants:
        with open(os.path.join(out, f"{v}.json")) as f:
            res = json.load(f)
        for i, (row, r) in enumerate(zip(rows, res)):
            s = SampleSet(z[f"{i}_wi"], z[f"{i}_wo"], z[f"{i}_y"], sigma=z[f"{i}_sigma"], mask=z[f"{i}_mask"],
                          weights=z[f"{i}_weights"] if f"{i}_weights" in z.files else None)
            t = table.setdefault(row["model"], {}).setdefault(v, {"right": 0, "n": 0, "silent": 0, "times": [],
                                                                    "errors": 0, "wrong": []})
            t["n"] += 1
            if "error" in r:
                t["errors"] += 1
                continue
            c_true = sweep.chi2(row["model"], s, row["truth"])
            try:
                c_fit = sweep.chi2(row["model"], s, r["params"])
            except Exception:  # noqa: BLE001 - params that are not finite
                c_fit = float("inf")
            right = c_fit <= c_true + max(sweep.SLACK_ABS, sweep.SLACK_REL * c_true)
            t["right"] += right
            t["silent"] += (not right) and r["converged"] and not r["warnings"]
            t["times"].append(r["seconds"])
            if not right:
                t["wrong"].append(f"{row['name']} ({row['geometry']}): chi2 {c_fit:.4g} vs truth {c_true:.4g}")
    lines = ["| model | " + " | ".join(f"{v} right | {v} median ms" for v in variants) + " |",
             "|---|" + "---|---|" * len(variants)]
    totals = {v: [0, 0] for v in variants}
    for model, per in table.items():
        cells = []
        for v in variants:
            t = per[v]
            totals[v][0] += t["right"]
            totals[v][1] += t["n"]
            med = 1e3 * float(np.median(t["times"])) if t["times"] else float("nan")
            err = f", {t['errors']} errors" if t["errors"] else ""
            sil = f", {t['silent']} silent" if t["silent"] else ""
            cells += [f"{t['right']}/{t['n']}{sil}{err}", f"{med:.1f}"]
        lines.append(f"| {model} | " + " | ".join(cells) + " |")
    lines.append("| **all** | " + " | ".join(f"**{a}/{b}** | " for a, b in totals.values()) + "|")
    wrong = [f"- {v}: {w}" for model, per in table.items() for v in variants for w in per[v]["wrong"]
             if v == "default"]
    text = "\n".join(lines) + ("\n\nFalse minima of the default:\n" + "\n".join(wrong) if wrong else "") + "\n"
    with open(os.path.join(out, "summary.md"), "w") as f:
        f.write(text)
    return text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-o", "--output", required=True)
    ap.add_argument("--k", type=int, default=10, help="random truths per model (default 10)")
    ap.add_argument("--full", action="store_true", help="full-size data (default: the test suite's small sets)")
    ap.add_argument("--before", metavar="CHECKOUT", help="also run the default fit of this checkout")
    ap.add_argument("--variants", default="default,single,starts8,starts64")
    ap.add_argument("--worker", nargs=2, metavar=("VARIANT", "OPTIONS_JSON"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker(args.output, args.worker[0], json.loads(args.worker[1]))
        return 0
    os.makedirs(args.output, exist_ok=True)
    make_cases(args.output, args.k, args.full)
    variants = args.variants.split(",")
    env = {**os.environ, "BRDFFIT_NO_CACHE": "1", "JAX_PLATFORMS": "cpu"}
    for v in variants:
        subprocess.run([sys.executable, __file__, "-o", args.output, "--worker", v, json.dumps(VARIANTS[v])],
                       check=True, env={**env, "PYTHONPATH": ROOT})
    if args.before:
        subprocess.run([sys.executable, __file__, "-o", args.output, "--worker", "before", "{}"], check=True,
                       env={**env, "PYTHONPATH": os.path.abspath(args.before)})
        variants.append("before")
    print(judge(args.output, variants))
    return 0


if __name__ == "__main__":
    sys.exit(main())
