"""Thin adapters to the optimizers of the stack: optimistix, jaxopt, nlopt, scipy.

Each takes the fit's :class:`~brdffit.fitting.Spec`, a start vector and the
data, and returns ``(x, cost, iterations, status)`` with status > 0 when the
backend reports success; :func:`brdffit.fitting.fit` builds the common
result.  Jitted pieces are cached per spec, so repeated fits do not recompile.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .fitting import Spec, residuals


# --- bounds for unconstrained solvers: the sine transform (MINUIT; James and Roos 1975) ---------
def to_box(u, lo, hi):
    """x = lo + (hi - lo) (sin u + 1) / 2: every u is feasible and a bound is reached at finite u."""
    return lo + (hi - lo) * 0.5 * (jnp.sin(u) + 1.0)


def from_box(x, lo, hi):
    return jnp.arcsin(jnp.clip(2.0 * (x - lo) / (hi - lo) - 1.0, -1.0, 1.0))


@functools.lru_cache(maxsize=None)
def _optimistix(spec: Spec, name: str, max_steps: int):
    import optimistix as optx

    lo, hi = jnp.asarray(spec.layout.lower), jnp.asarray(spec.layout.upper)
    tol = dict(rtol=1e-10, atol=1e-12)

    def res(u, d):
        return residuals(spec, to_box(u, lo, hi), d)

    def run(x0, d):
        u0 = from_box(x0, lo, hi)
        if name == "bfgs":
            sol = optx.minimise(lambda u, d: 0.5 * jnp.mean(res(u, d) ** 2), optx.BFGS(rtol=1e-9, atol=1e-12), u0, d,
                                max_steps=max_steps, throw=False)
        else:
            solver = {"lm": optx.LevenbergMarquardt, "dogleg": optx.Dogleg, "gn": optx.GaussNewton}[name](**tol)
            sol = optx.least_squares(res, solver, u0, d, max_steps=max_steps, throw=False)
        x = to_box(sol.value, lo, hi)
        r = residuals(spec, x, d)
        ok = sol.result == optx.RESULTS.successful
        return x, 0.5 * r @ r, sol.stats["num_steps"], jnp.where(ok, 1, 0)

    return jax.jit(run)


@functools.lru_cache(maxsize=None)
def _jaxopt(spec: Spec, max_steps: int):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import jaxopt  # unmaintained; imported only here

    lo, hi = jnp.asarray(spec.layout.lower), jnp.asarray(spec.layout.upper)

    def cost(x, d):  # per residual, so that tolerances do not depend on the sample count
        r = residuals(spec, x, d)
        return 0.5 * r @ r / r.size

    solver = jaxopt.LBFGSB(fun=cost, maxiter=max_steps, tol=1e-9, jit=True)

    def run(x0, d):
        # jaxopt does not move an out-of-bounds start into the box: clip it
        params, state = solver.run(jnp.clip(x0, lo, hi), bounds=(lo, hi), d=d)
        return params, cost(params, d) * d["y"].size, state.iter_num, jnp.where(state.iter_num < max_steps, 1, 0)

    return jax.jit(run)


@functools.lru_cache(maxsize=None)
def _value_and_grad(spec: Spec):
    def cost(x, d):  # per residual, so that tolerances do not depend on the sample count
        r = residuals(spec, x, d)
        return 0.5 * r @ r / r.size

    return jax.jit(jax.value_and_grad(cost))


NLOPT_ALGORITHMS = {
    "nlopt-lbfgs": ("LD_LBFGS", False), "nlopt-slsqp": ("LD_SLSQP", False), "nlopt-bobyqa": ("LN_BOBYQA", False),
    "nlopt-crs2": ("GN_CRS2_LM", True), "nlopt-isres": ("GN_ISRES", True), "nlopt-mlsl": ("G_MLSL_LDS", True),
    "nlopt-direct": ("GN_DIRECT_L", True),
}


def _nlopt(method: str, spec: Spec, x0, d, max_steps: int):
    import nlopt

    vg = _value_and_grad(spec)
    lo, hi = spec.layout.lower, spec.layout.upper
    count = [0]

    def objective(x, grad):
        count[0] += 1
        v, g = vg(jnp.asarray(x), d)
        if grad.size > 0:
            grad[:] = np.asarray(g)  # nlopt wants the gradient filled in place
        return float(v)

    def run(alg, start, maxeval, local=None):
        opt = nlopt.opt(getattr(nlopt, alg), len(start))
        opt.set_lower_bounds(lo)
        opt.set_upper_bounds(hi)
        opt.set_min_objective(objective)
        opt.set_maxeval(maxeval)
        opt.set_ftol_rel(1e-12)
        opt.set_xtol_rel(1e-10)
        if local is not None:
            opt.set_local_optimizer(local)
        x = opt.optimize(np.clip(start, lo, hi))
        return x, opt.last_optimum_value(), opt.last_optimize_result()

    name, is_global = NLOPT_ALGORITHMS[method]
    if name == "G_MLSL_LDS":
        local = nlopt.opt(nlopt.LD_LBFGS, len(x0))
        local.set_ftol_rel(1e-10)
        local.set_maxeval(200)
        x, v, code = run(name, x0, 20 * max_steps, local)
    elif is_global:
        x, v, code = run(name, x0, 20 * max_steps)
        x, v, code = run("LD_LBFGS", x, 5 * max_steps)  # local polish of the global search
    else:
        x, v, code = run(name, x0, 5 * max_steps)
    return np.asarray(x), float(v) * d["y"].size, count[0], 1 if code > 0 else 0


def _scipy(spec: Spec, x0, d, max_steps: int):
    from scipy.optimize import least_squares

    f = _residual_and_jac(spec)
    lo, hi = spec.layout.lower, spec.layout.upper
    sol = least_squares(lambda x: np.asarray(f(jnp.asarray(x), d)[0]), np.clip(x0, lo, hi),
                        jac=lambda x: np.asarray(f(jnp.asarray(x), d)[1]), bounds=(lo, hi), method="trf",
                        x_scale="jac", max_nfev=max_steps * 5)
    return sol.x, float(sol.cost), int(sol.nfev), 1 if sol.status > 0 else 0


@functools.lru_cache(maxsize=None)
def _residual_and_jac(spec: Spec):
    return jax.jit(lambda x, d: (residuals(spec, x, d), jax.jacfwd(lambda z: residuals(spec, z, d))(x)))


def run(method: str, spec: Spec, x0, d, max_steps: int):
    """Run backend ``method`` from x0; returns (x, cost, iterations, status)."""
    if method.startswith("optimistix-"):
        out = _optimistix(spec, method.split("-", 1)[1], max_steps)(jnp.asarray(x0), d)
        x, c, n, s = (np.asarray(a) for a in out)
        return x, float(c), int(n), int(s)
    if method == "jaxopt-lbfgsb":
        x, c, n, s = (np.asarray(a) for a in _jaxopt(spec, max_steps)(jnp.asarray(x0), d))
        return x, float(c), int(n), int(s)
    if method in NLOPT_ALGORITHMS:
        return _nlopt(method, spec, np.asarray(x0, float), d, max_steps)
    if method == "scipy-trf":
        return _scipy(spec, np.asarray(x0, float), d, max_steps)
    raise ValueError(method)
