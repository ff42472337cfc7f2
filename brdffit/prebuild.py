"""Export the built-in models' fit functions ahead of their first use (optional).

A fit exports the functions it needs the first time it runs them (see
:mod:`brdffit.aot`); ``python -m brdffit.prebuild [MODEL ...]`` does it ahead of
time for the given models (all built-in models and sums of :mod:`brdffit.sweep`
by default), with 1 and 3 channels: what a default fit prepares first (the scan,
the solve from one start, the summary, and the same for a surrogate), each with
symbolic sample and start counts.  For an image or a shared machine that should
have every first fit trace nothing; about 2 minutes on 2 cores for every model,
a second when every module is current.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from . import aot


def build(models=None, channels=(1, 3), report=None) -> list:
    """Export the functions a default fit of each built-in model (and sum of brdffit.sweep) calls first, for 1
    and 3 channels, into :func:`brdffit.aot.exports_folder`; existing modules are kept.  Returns (function,
    outcome) pairs."""
    from .fitting.api import method_for
    from .fitting.problem import Spec, prepare_data
    from .fitting.search import prepare
    from .fitting.solvers import summary_fn
    from .models import get_model
    from .samples import SampleSet
    from .sweep import models as sweep_models

    n = 600
    z = np.linspace(0.2, 0.9, n)
    dirs = np.stack([np.sqrt(1 - z * z), np.zeros(n), z], axis=1)
    with aot.building() as built:
        for name in models or sweep_models():
            for c in channels:
                samples = SampleSet(dirs, dirs[::-1].copy(), np.full((n, c), 0.1),
                                    channels=("value",) if c == 1 else tuple(f"c{k}" for k in range(c)))
                spec = Spec(get_model(name), c, "wls")
                d_host = prepare_data(samples, "wls")
                try:
                    prepare(spec, d_host, 0, method_for(spec, "auto"), 200)
                    summary_fn(spec).prepare(np.zeros(spec.layout.size), d_host, np.asarray(False))
                except Exception as e:  # noqa: BLE001 - this model's first fits trace; the others still gain
                    built.append((f"{name}/{c}", f"not exported: {type(e).__name__}: {e}", None))
                if report is not None:
                    report(name, c)
    return [(name, how) for name, how, _ in built]


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    t0 = time.perf_counter()
    verbose = "-v" in argv
    models = [a for a in argv if not a.startswith("-")] or None
    if aot.exports_folder() is None:
        print("brdffit: error: no cache folder of your own to export into (see BRDFFIT_CACHE_DIR)", file=sys.stderr)
        return 1
    done = build(models, report=(lambda m, c: print(f"  {m} ({c} channel{'s' if c > 1 else ''})", flush=True))
                 if verbose else None)
    made = sum(1 for _, how in done if how == "exported")
    kept = sum(1 for _, how in done if how == "current")
    print(f"brdffit: {made} exported modules built, {kept} current, in {time.perf_counter() - t0:.0f} s "
          f"({aot.exports_folder()}); {len(done) - made - kept} functions left to trace at first use", flush=True)
    for name, how in done:
        if how not in ("exported", "current") and verbose:
            print(f"  {name}: {how}")
    if done and not made + kept:
        print(f"brdffit: error: no module could be exported in this environment ({done[0][1]}); "
              f"run it with the Python brdffit is installed in", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # python -m brdffit.prebuild
    sys.exit(main())
