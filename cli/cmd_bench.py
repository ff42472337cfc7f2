"""``brdffit bench``: the benchmark grid (fits against a scipy baseline, MCMC, renderer, throughput)."""

from __future__ import annotations


def add_parser(sub):
    p = sub.add_parser(
        "bench", help="benchmark fits against scipy, MCMC, the renderer and model throughput",
        description="Fit synthetic data of known truth over a grid of models, optimizers, sample counts and noise "
                    "levels, next to scipy.optimize.least_squares on a numpy model; then MCMC, renderer frame "
                    "times and model throughput. Writes DIR/results.csv, mcmc.csv, render.csv, throughput.csv, "
                    "results.md, machine.json, pareto.png and throughput.png.")
    p.add_argument("--output", "-o", required=True, metavar="DIR", help="output folder (made if missing)")
    p.add_argument("--quick", action="store_true", help="a small grid, under two minutes (the CI smoke test)")
    p.add_argument("--cache", action="store_true",
                   help="keep the persistent XLA compilation cache on (default off: compile times are real)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(run=run)


def run(args):
    import os

    from .common import output_folder

    output_folder(args.output, "-o")
    if not args.cache:
        os.environ["BRDFFIT_NO_CACHE"] = "1"  # read when brdffit is first imported, just below
    from brdffit import bench

    res = bench.run(args.output, quick=args.quick, progress=not args.no_progress)
    fits = [r for r in res["fits"] if r["method"] != bench.BASELINE]
    best = min(fits, key=lambda r: r["run_vs_baseline"])
    print(f"{len(res['fits'])} fit configurations in {res['machine']['seconds']} s; fastest against the baseline: "
          f"{best['method']} on {best['model']}, n = {best['n_samples']}: {1 / best['run_vs_baseline']:.3g}x faster (warm)")
    print(f"wrote {os.path.join(args.output, 'results.csv')} and results.md, pareto.png, throughput.png")
    return 0
