"""Stress test: non-finite values and gradients at the edges, and fits that must be right or flagged.

Two parts, both run by ``brdffit stress`` and by the tests:

* :func:`nonfinite_counts` evaluates every model, and its gradients with
  respect to parameters and both directions, over :func:`stress_directions`
  (theta 0 and 89.999 deg, wi = wo, mirror pairs, below the horizon) and
  :func:`extreme_param_sets` (every parameter at and near each bound) in
  float32 and float64, and counts the non-finite numbers.  The count must be 0.
* :func:`fit_cases` fits from deliberately bad starts and on degenerate data
  (a single incident angle, a handful of samples, all in-plane).  Each result
  must be *right* (parameters within a tolerance of the truth) or *flagged*
  (``FitResult.converged`` is False or ``FitResult.warnings`` is not empty);
  a fit that is neither is *silently wrong*, and the count of those must be 0.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

import jax
import jax.numpy as jnp
from .angles import to_angles, to_dirs
from .models import Model, get_model, list_models
from .params import Layout

#: models swept beyond the registry: sums of lobes
SUMS = ("lambert+ggx", "oren_nayar+beckmann+ggx")
#: a fit is right when every parameter is within this relative error of the truth (absolute below 0.02),
#: or within 3 of its own standard errors (an honest uncertainty is not silently wrong)
RIGHT_TOLERANCE = 0.1
#: cases that the fitter of today gets silently wrong (strict xfails in the tests).  Empty: the two false
#: minima of variable projection from a lobe at the wrong bound are now flagged by the reduced chi-square
#: warning, and Ward's alpha_y on its bound in-plane by the identifiability check (which includes bounds).
KNOWN_SILENT: tuple[str, ...] = ()


def _d(theta_deg, phi_deg):
    return to_dirs(math.radians(theta_deg), math.radians(phi_deg))


def stress_directions():
    """theta 0, 89.999 deg, wi = wo, mirror pairs, below the horizon, grazing opposite pairs.

    Returns ``(wi, wo)``, two (N, 3) arrays of unit vectors.
    """
    n = np.array([0.0, 0.0, 1.0])
    thetas = [0.0, 1e-6, 30.0, 60.0, 89.0, 89.999]
    out = []
    for ti in thetas:
        for to in thetas:
            for dphi in (0.0, 90.0, 180.0):
                out.append((_d(ti, 0), _d(to, dphi)))
    out += [(_d(89.999, 0), _d(89.999, 180)), (_d(89.999, 0), _d(89.999, 0)), (n, n)]
    below = _d(45, 0) * np.array([1, 1, -1])
    out += [(below, n), (n, below), (below, below), (_d(90, 0), n), (n, _d(90, 30))]
    wi, wo = zip(*out)
    return np.array(wi), np.array(wo)


def extreme_param_sets(model: Model) -> list[dict]:
    """Every parameter at its bounds and near them, others at defaults; plus all at lower / upper."""
    base = model.defaults()
    sets = [base, {s.name: s.lower for s in model.params}, {s.name: s.upper for s in model.params}]
    for s in model.params:
        for v in (s.lower, s.upper, s.lower + 1e-6 * (s.upper - s.lower)):
            sets.append({**base, s.name: v})
    return sets


def value_and_grads_fn(model: Model):
    """A jitted ``(x, wi, wo) -> (f, (df/dx, df/dwi, df/dwo))`` of the summed model, one channel."""
    layout = Layout(model, 1)

    def total(x, wi, wo):
        return jnp.sum(model.eval(layout.unflatten(x), wi, wo))

    @jax.jit
    def fn(x, wi, wo):
        return model.eval(layout.unflatten(x), wi, wo), jax.grad(total, argnums=(0, 1, 2))(x, wi, wo)

    return fn


def nonfinite_counts(models=None, dtypes=(np.float64, np.float32), progress=False) -> list[dict]:
    """One row per model and dtype: evaluations made and non-finite values / gradients / negative values found."""
    from .progress import track

    models = list(models or [*list_models(), *SUMS])
    wi0, wo0 = stress_directions()
    rows = []
    for name in track(models, "stress: values and gradients", "model", enabled=progress):
        m = get_model(name)
        layout = Layout(m, 1)
        fn = value_and_grads_fn(m)
        for dtype in dtypes:
            wi, wo = jnp.asarray(wi0, dtype), jnp.asarray(wo0, dtype)
            bad = {"value": 0, "d/dparams": 0, "d/dwi": 0, "d/dwo": 0}
            negative, n_eval, worst = 0, 0, None
            for p in extreme_param_sets(m):
                val, (gx, gi, go) = fn(jnp.asarray(layout.flatten(p), dtype), wi, wo)
                n_eval += val.size
                for arr, what in ((val, "value"), (gx, "d/dparams"), (gi, "d/dwi"), (go, "d/dwo")):
                    k = int(np.count_nonzero(~np.isfinite(np.asarray(arr))))
                    bad[what] += k
                    if k and worst is None:
                        worst = f"{what} at {p}"
                negative += int(np.count_nonzero(np.asarray(val) < 0))
            rows.append({"model": name, "dtype": np.dtype(dtype).name, "evaluations": n_eval,
                         "param_sets": len(extreme_param_sets(m)), "directions": len(wi0), **bad,
                         "negative": negative, "nonfinite": sum(bad.values()), "first_bad": worst or ""})
    return rows


# --- fits that must be right or flagged --------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class FitCase:
    """One deliberately hard fit: data from ``make()``, a start ``x0`` (None: the data-driven guess)."""

    name: str
    model: str
    truth: dict
    make: object  # () -> SampleSet
    x0: dict | None = None
    optimizer: str = "auto"


def _gen(model, truth, geometry, seed=0, **opts):
    from . import synth

    return synth.generate(model, truth, geometry, seed=seed, noise=synth.Instrument(gain=0.01, floor=1e-4),
                          **opts)[0]


def _single_incidence(model, truth):
    s = _gen(model, truth, "gonio")
    ti = np.degrees(to_angles(s.wi)[0])
    return s.subset(np.abs(ti - 45.0) < 1e-6)


def fit_cases() -> list[FitCase]:
    """The bad starts and degenerate data sets of the stress test."""
    ct = {"kd": [0.5, 0.2, 0.1], "f0": [0.04, 0.05, 0.06], "roughness": 0.3}
    ggx = {"kd": 0.2, "f0": 0.05, "alpha_x": 0.1, "alpha_y": 0.3}
    ward = {"kd": 0.2, "ks": 0.1, "alpha_x": 0.1, "alpha_y": 0.3}
    bp = {"kd": 0.3, "ks": 2.0, "exponent": 40.0}
    gonio = lambda m, t: lambda: _gen(m, t, "gonio")  # noqa: E731
    cases = []
    for opt in ("auto", "lm"):
        cases += [
            FitCase(f"bad start: roughness at lower bound ({opt})", "cook_torrance", ct, gonio("cook_torrance", ct),
                    {"kd": 1.0, "f0": 1.0, "roughness": 1e-4}, opt),
            FitCase(f"bad start: roughness at upper bound ({opt})", "cook_torrance", ct, gonio("cook_torrance", ct),
                    {"kd": 0.0, "f0": 0.0, "roughness": 1.0}, opt),
            FitCase(f"bad start: alpha swapped and at bounds ({opt})", "ggx", ggx, gonio("ggx", ggx),
                    {"kd": 1.0, "f0": 1.0, "alpha_x": 1e-4, "alpha_y": 1.0}, opt),
            FitCase(f"bad start: exponent at upper bound ({opt})", "blinn_phong", bp, gonio("blinn_phong", bp),
                    {"kd": 0.0, "ks": 0.0, "exponent": 1e4}, opt),
        ]
    cases += [
        FitCase("single incident angle (45 deg)", "cook_torrance", ct, lambda: _single_incidence("cook_torrance", ct)),
        FitCase("single incident angle, anisotropic", "ggx", ggx, lambda: _single_incidence("ggx", ggx)),
        FitCase("a handful of samples (12)", "cook_torrance", ct,
                lambda: _gen("cook_torrance", ct, "hemisphere", seed=3, n=12)),
        FitCase("a handful of samples (8), anisotropic", "ggx", ggx, lambda: _gen("ggx", ggx, "hemisphere", n=8)),
        FitCase("all in-plane, anisotropic ggx", "ggx", ggx, lambda: _gen("ggx", ggx, "inplane")),
        FitCase("all in-plane, anisotropic ward", "ward", ward, lambda: _gen("ward", ward, "inplane")),
        FitCase("all in-plane, isotropic", "cook_torrance", ct, lambda: _gen("cook_torrance", ct, "inplane")),
    ]
    return cases


def truth_vector(model, n_channels: int, truth: dict) -> np.ndarray:
    """The flat parameter vector of ``truth`` (missing parameters at their defaults)."""
    from .params import broadcast_channels

    m = get_model(model)
    return Layout(m, n_channels).flatten({k: np.asarray(v, float) for k, v in broadcast_channels(
        m, {**m.defaults(), **truth}, n_channels).items()})


def param_error(model, n_channels: int, x, truth: dict, stderr=None) -> float:
    """Largest error over the parameters, relative to the truth (absolute where the truth is below 0.02).

    With ``stderr`` (flat, NaN where unknown) an error within 3 standard errors counts as 0.
    """
    want = truth_vector(model, n_channels, truth)
    e = np.abs(np.asarray(x) - want)
    if stderr is not None:
        e = np.where(np.isfinite(stderr) & (e <= 3 * np.nan_to_num(stderr, nan=0.0)), 0.0, e)
    return float(np.max(e / np.maximum(np.abs(want), 0.02)))


def run_fit_case(case: FitCase, tolerance: float = RIGHT_TOLERANCE) -> dict:
    """Fit one case; its verdict is ``right``, ``flagged`` or ``silently wrong``."""
    from .fitting import fit

    s = case.make()
    r = fit(s, case.model, optimizer=case.optimizer, x0=case.x0)
    err = param_error(case.model, s.n_channels, r.x, case.truth)
    within = param_error(case.model, s.n_channels, r.x, case.truth, np.sqrt(np.abs(np.diagonal(r.cov))))
    right = bool(np.isfinite(within) and within <= tolerance)
    flagged = (not r.converged) or bool(r.warnings)
    verdict = "right" if right else ("flagged" if flagged else "silently wrong")
    return {"case": case.name, "model": case.model, "optimizer": r.optimizer, "n_samples": s.n,
            "param_err": err, "beyond_3_stderr": within, "chi2_dof": r.loss, "converged": r.converged, "warnings": len(r.warnings), "verdict": verdict,
            "message": r.message if not r.warnings else r.warnings[0]}


def run(models=None, fits=True, progress=False) -> dict:
    """The whole stress test: ``{"nonfinite": rows, "fits": rows, "nonfinite_total", "silently_wrong"}``; with
    ``models``, of those models alone (their hard fits too)."""
    from .progress import track

    # every name resolved before any work (an unknown one was refused after the progress bar had started), and
    # the hard fits limited to those models as well
    names = None if models is None else [get_model(m).name for m in models]
    rows = nonfinite_counts(names, progress=progress)
    fit_rows = []
    if fits:
        cases = [c for c in fit_cases() if names is None or c.model in names]
        for case in track(cases, "stress: hard fits", "case", enabled=progress):
            fit_rows.append(run_fit_case(case))
    return {"nonfinite": rows, "fits": fit_rows, "nonfinite_total": sum(r["nonfinite"] for r in rows),
            "negative_total": sum(r["negative"] for r in rows),
            "silently_wrong": sum(r["verdict"] == "silently wrong" for r in fit_rows)}


__all__ = ["FitCase", "KNOWN_SILENT", "RIGHT_TOLERANCE", "extreme_param_sets", "fit_cases", "nonfinite_counts", "param_error",
           "run", "run_fit_case", "stress_directions", "truth_vector", "value_and_grads_fn"]
