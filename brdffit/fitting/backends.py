"""Thin adapters to the optimizers of the stack: optimistix, jaxopt, nlopt, scipy.

Each takes the fit's :class:`~.problem.Spec`, a start vector and the data,
and returns the same :class:`~.solution.Solution` as brdffit's own solvers,
its native status mapped into :class:`~.solution.RESULTS` here, once.  Jitted
pieces are cached per spec, so repeated fits do not recompile.
"""

from __future__ import annotations

import functools

import numpy as np

import jax
import jax.numpy as jnp
from .problem import Spec, residuals
from .solution import RESULTS, Solution

OPTIMIZERS = {
    "optimistix-lm": "optimistix.LevenbergMarquardt (bounds by a sine transform)",
    "optimistix-dogleg": "optimistix.Dogleg (bounds by a sine transform)",
    "optimistix-gn": "optimistix.GaussNewton (bounds by a sine transform)",
    "optimistix-bfgs": "optimistix.BFGS on the cost (bounds by a sine transform)",
    "jaxopt-lbfgsb": "jaxopt.LBFGSB with native box bounds",
    "nlopt-lbfgs": "nlopt LD_LBFGS", "nlopt-slsqp": "nlopt LD_SLSQP", "nlopt-bobyqa": "nlopt LN_BOBYQA",
    "nlopt-crs2": "nlopt GN_CRS2_LM global search + LD_LBFGS polish",
    "nlopt-isres": "nlopt GN_ISRES global search + LD_LBFGS polish",
    "nlopt-mlsl": "nlopt G_MLSL_LDS with LD_LBFGS local searches",
    "nlopt-direct": "nlopt GN_DIRECT_L global search + LD_LBFGS polish",
    "scipy-trf": "scipy.optimize.least_squares (trf) with JAX residual and Jacobian",
}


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
        steps_out = sol.stats["num_steps"] >= max_steps
        result = jnp.where(ok, RESULTS.SUCCESSFUL, jnp.where(steps_out, RESULTS.MAX_STEPS, RESULTS.FAILED))
        return Solution(x, 0.5 * r @ r, sol.stats["num_steps"], result)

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
        result = jnp.where(state.iter_num < max_steps, RESULTS.SUCCESSFUL, RESULTS.MAX_STEPS)
        return Solution(params, cost(params, d) * d["y"].size, state.iter_num, result)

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
    # nlopt: 1 success, 2 stopval, 3 ftol, 4 xtol reached; 5 maxeval, 6 maxtime; negative: failure
    result = {3: RESULTS.FTOL, 4: RESULTS.XTOL, 5: RESULTS.MAX_STEPS}.get(
        code, RESULTS.SUCCESSFUL if code > 0 else RESULTS.FAILED)
    return Solution(np.asarray(x), float(v) * d["y"].size, count[0], int(result))


def _scipy(spec: Spec, x0, d, max_steps: int):
    from scipy.optimize import least_squares

    f = _residual_and_jac(spec)
    lo, hi = spec.layout.lower, spec.layout.upper
    sol = least_squares(lambda x: np.asarray(f(jnp.asarray(x), d)[0]), np.clip(x0, lo, hi),
                        jac=lambda x: np.asarray(f(jnp.asarray(x), d)[1]), bounds=(lo, hi), method="trf",
                        x_scale="jac", max_nfev=max_steps * 5)
    # scipy: 1 gtol, 2 ftol, 3 xtol, 4 ftol and xtol; 0 max_nfev; -1 failure
    result = {0: RESULTS.MAX_STEPS, 1: RESULTS.GTOL, 2: RESULTS.FTOL, 3: RESULTS.XTOL, 4: RESULTS.FTOL}.get(
        sol.status, RESULTS.FAILED)
    return Solution(sol.x, float(sol.cost), int(sol.nfev), int(result))


@functools.lru_cache(maxsize=None)
def _residual_and_jac(spec: Spec):
    return jax.jit(lambda x, d: (residuals(spec, x, d), jax.jacfwd(lambda z: residuals(spec, z, d))(x)))


def _host(sol: Solution) -> Solution:
    return Solution(np.asarray(sol.x), float(sol.cost), int(sol.steps), int(sol.result))


def run(method: str, spec: Spec, x0, d, max_steps: int) -> Solution:
    """Run backend ``method`` (a key of :data:`OPTIMIZERS`) from x0."""
    if method.startswith("optimistix-"):
        return _host(_optimistix(spec, method.split("-", 1)[1], max_steps)(jnp.asarray(x0), d))
    if method == "jaxopt-lbfgsb":
        return _host(_jaxopt(spec, max_steps)(jnp.asarray(x0), d))
    if method in NLOPT_ALGORITHMS:
        return _nlopt(method, spec, np.asarray(x0, float), d, max_steps)
    return _scipy(spec, np.asarray(x0, float), d, max_steps)
