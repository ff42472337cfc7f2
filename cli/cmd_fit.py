"""``brdffit fit``: fit one or more models to a sample file (or a folder of them)."""

from __future__ import annotations

import os


def add_parser(sub):
    p = sub.add_parser("fit", help="fit models to gonioreflectometer samples (CSV, MERL .binary, ASTM)")
    p.add_argument("file", help="sample file, or a folder of sample files (batch fit)")
    p.add_argument("--model", "-m", default="cook_torrance",
                   help="model name, a sum such as lambert+ggx, a comma list, or 'all' (default cook_torrance)")
    p.add_argument("--optimizer", default="auto", help="solver (see 'brdffit fit --list-optimizers'); default auto")
    p.add_argument("--loss", default="wls", help="wls, cosine, log, cbrt, huber, cauchy (default wls)")
    p.add_argument("--loss-scale", type=float, default=None, help="scale of the robust losses")
    p.add_argument("--starts", type=int, default=1, help="multi-start: number of starts (space-filling design)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=200)
    p.add_argument("--radians", action="store_true", help="angles of the CSV file are in radians")
    p.add_argument("--merl-positions", choices=("centre", "edge"), default="centre")
    p.add_argument("--no-weights", action="store_true", help="ignore solid-angle weights of a MERL grid")
    p.add_argument("--output", "-o", help="FIT.json (a folder for a batch)")
    p.add_argument("--mcmc", action="store_true", help="sample the posterior with emcee after the fit")
    p.add_argument("--walkers", type=int, default=None, help="MCMC walkers (default: 4 x parameters, even)")
    p.add_argument("--steps", type=int, default=2000, help="MCMC steps per walker")
    p.add_argument("--noise-scale", action="store_true", help="MCMC: fit an unknown noise scale too")
    p.add_argument("--likelihood", default="gaussian", help="MCMC likelihood: gaussian or student")
    p.add_argument("--prior", action="append", default=[], metavar="NAME=uniform|loguniform",
                   help="MCMC prior of one parameter (default uniform within its bounds)")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def _fmt(v, e):
    if isinstance(v, list):
        return ", ".join(_fmt(a, b) for a, b in zip(v, e))
    if e is None:
        return f"{v:.6g} (at bound)"
    return f"{v:.6g} ± {e:.2g}"


def print_fit(r):
    print(f"model {r.model}   optimizer {r.optimizer}   loss {r.loss_name}   samples {r.n_samples}"
          f"   channels {','.join(r.channels)}")
    js = r.to_json()
    width = max(len(k) for k in js["params"])
    for k, v in js["params"].items():
        print(f"  {k:<{width}}  {_fmt(v, js['stderr'][k])}")
    print(f"  loss {r.loss:.6g}   rmse {r.rmse:.6g}   time {r.seconds:.3f} s   iterations {r.iterations}   "
          f"{'converged' if r.converged else 'NOT converged'}")
    for w in r.warnings:
        print(f"  warning: {w}")


def print_comparison(results):
    best = results[0].bic
    print(f"{'model':<28} {'params':>6} {'rmse':>12} {'loss':>12} {'AIC':>12} {'BIC':>12} {'dBIC':>9}")
    for r in results:
        print(f"{r.model:<28} {len(r.x):>6} {r.rmse:>12.5g} {r.loss:>12.5g} {r.aic:>12.1f} {r.bic:>12.1f} "
              f"{r.bic - best:>9.1f}")
    print(f"best by BIC: {results[0].model}")


def _models(text):
    import brdffit

    if text.strip() == "all":
        return brdffit.list_models()
    names = [t.strip() for t in text.split(",") if t.strip()]
    for n in names:
        brdffit.get_model(n)  # validates
    return names


def run(args):
    import json

    import brdffit
    from brdffit import fitting, io
    from brdffit.atomic import atomic_write
    from brdffit.errors import BrdfError

    if args.loss not in fitting.LOSSES:
        raise BrdfError(f"unknown loss '{args.loss}' (known: {', '.join(fitting.LOSSES)})")
    if args.optimizer not in fitting.OPTIMIZERS:
        raise BrdfError(f"unknown optimizer '{args.optimizer}' (known: {', '.join(fitting.OPTIMIZERS)})")
    if args.starts < 1:
        raise BrdfError(f"--starts must be at least 1, not {args.starts}")
    models = _models(args.model)
    if args.mcmc:
        from brdffit import mcmc

        mcmc.check_options(args.walkers, args.steps, brdffit.get_model(models[0]), args.likelihood, args.prior)
    if os.path.isdir(args.file):
        return _batch(args, models[0])
    samples = io.load_samples(args.file, radians=args.radians or None, positions=args.merl_positions)
    kw = dict(optimizer=args.optimizer, loss=args.loss, starts=args.starts, seed=args.seed,
              max_steps=args.max_steps, loss_scale=args.loss_scale, use_weights=not args.no_weights)
    results = fitting.compare(samples, models, **kw) if len(models) > 1 else [fitting.fit(samples, models[0], **kw)]
    for r in results:
        print_fit(r)
    if len(results) > 1:
        print_comparison(results)
    out = results[0].to_json()
    out["source"] = os.path.abspath(args.file)
    if len(results) > 1:
        out["fits"] = [r.to_json() for r in results]
        out["best"] = results[0].model
    if args.mcmc:
        from brdffit import mcmc

        post = mcmc.sample(samples, results[0], walkers=args.walkers, steps=args.steps, seed=args.seed,
                           noise_scale=args.noise_scale, likelihood=args.likelihood,
                           priors=mcmc.parse_priors(args.prior), progress=not args.quiet,
                           chain_path=(os.path.splitext(args.output)[0] + ".chain.npz") if args.output else None)
        out.update(post)
        mcmc.print_summary(post)
    if args.output:
        with atomic_write(args.output) as f:
            json.dump(out, f, indent=2)
        print(f"wrote {args.output}")
    return 0


def _batch(args, model):
    import json

    from brdffit import fitting, io
    from brdffit.atomic import atomic_write
    from brdffit.errors import BrdfError

    files = sorted(f for f in os.listdir(args.file) if os.path.splitext(f)[1].lower() in io.FORMATS)
    if not files:
        raise BrdfError(f"{args.file}: no sample files (.csv, .binary, .astm, .txt) in this folder")
    if not args.output:
        raise BrdfError("a batch fit needs --output FOLDER")
    sets = [io.load_samples(os.path.join(args.file, f), radians=args.radians or None) for f in files]
    results = fitting.fit_batch(sets, model, loss=args.loss, max_steps=args.max_steps, progress=not args.quiet)
    os.makedirs(args.output, exist_ok=True)
    rows = ["file,model,rmse,loss,converged," + ",".join(results[0].labels)]
    for f, r in zip(files, results):
        js = r.to_json()
        js["source"] = os.path.abspath(os.path.join(args.file, f))
        with atomic_write(os.path.join(args.output, os.path.splitext(f)[0] + ".fit.json")) as fh:
            json.dump(js, fh, indent=2)
        rows.append(f"{f},{r.model},{r.rmse:.6g},{r.loss:.6g},{r.converged}," + ",".join(f"{v:.6g}" for v in r.x))
        print(f"{f:<32} rmse {r.rmse:.5g}  {'converged' if r.converged else 'NOT converged'}")
    with atomic_write(os.path.join(args.output, "summary.csv")) as fh:
        fh.write("\n".join(rows) + "\n")
    print(f"wrote {len(files)} fits and summary.csv to {args.output}")
    return 0
