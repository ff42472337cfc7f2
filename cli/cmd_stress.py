"""``brdffit stress``: non-finite values and gradients at the edges, and hard fits that must be right or flagged."""

from __future__ import annotations


def add_parser(sub):
    p = sub.add_parser(
        "stress", help="count non-finite values/gradients at extreme parameters and directions; hard fits",
        description="Evaluate every model and its gradients at and near every parameter bound and at extreme "
                    "directions (theta 0, 89.999 deg, wi = wo, mirror pairs, below the horizon) in float32 and "
                    "float64 and count non-finite numbers; then fit from bad starts and on degenerate data and "
                    "check each result is right or flagged. Exit status 1 if any count is not zero.")
    p.add_argument("--model", "-m", action="append", metavar="NAME", help="only this model (repeatable)")
    p.add_argument("--no-fits", action="store_true", help="skip the hard fits")
    p.add_argument("--output", "-o", metavar="FILE.json", help="also write the counts as JSON")
    p.set_defaults(run=run)


def run(args):
    from brdffit import stress
    from brdffit.atomic import write_text
    from brdffit.results import dumps

    from .common import output_file

    output_file(args.output, (".json",), "-o", required=False)
    res = stress.run(args.model, fits=not args.no_fits, progress=True)
    for r in res["nonfinite"]:
        if r["nonfinite"] or r["negative"]:
            print(f"  {r['model']:<28} {r['dtype']:<8} non-finite {r['nonfinite']}, negative {r['negative']}: "
                  f"{r['first_bad']}")
    n_eval = sum(r["evaluations"] for r in res["nonfinite"])
    print(f"values and gradients: {n_eval} evaluations of {len(res['nonfinite']) // 2} models in float32 and "
          f"float64: {res['nonfinite_total']} non-finite, {res['negative_total']} negative")
    for r in res["fits"]:
        print(f"  {r['verdict']:<15} {r['case']:<46} {r['model']:<14} error {r['param_err']:.3g}, "
              f"chi2/dof {r['chi2_dof']:.3g}, {'converged' if r['converged'] else 'not converged'}, "
              f"{r['warnings']} warnings")
    if res["fits"]:
        print(f"hard fits: {len(res['fits'])}, silently wrong: {res['silently_wrong']}")
    if args.output:
        write_text(args.output, dumps(res))  # strict JSON: a chi-square that is not finite is null
    return 1 if res["nonfinite_total"] or res["negative_total"] or res["silently_wrong"] else 0
