"""A box-constrained Levenberg-Marquardt solver, written to be jitted and vmapped whole.

Why our own: a warm optimistix Levenberg-Marquardt fit of cook_torrance to
10,000 samples x 3 channels measured 45-57 ms here, far above the ~1 ms of
arithmetic it needs; the gap is per-step overhead.  This solver is one
``lax.while_loop`` over a few dense P x P normal-equation solves, with the
Jacobian from one batched forward-mode pass (``jax.jacfwd``), so a fit is a
single dispatch.  optimistix stays available as a backend (``fitting.py``).

Bounds are handled by projection (Kanzow, Yamashita, Fukushima 2004,
"Levenberg-Marquardt methods with strong local convergence properties for
solving nonlinear equations with convex constraints"): the trial point is
clipped into the box, and variables held at a bound by a gradient pointing
outward are frozen for that step, so an optimum on a bound is reached in a
few steps with no transform.  Damping follows Nielsen 1999 (gain ratio).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

# Termination codes
RUNNING, FTOL, XTOL, GTOL, MAX_STEPS, STALLED = 0, 1, 2, 3, 4, 5
MESSAGES = {FTOL: "converged (relative reduction of the cost below ftol)",
            XTOL: "converged (step below xtol)", GTOL: "converged (gradient below gtol)",
            MAX_STEPS: "stopped at the step limit", STALLED: "stalled (no decrease possible at machine precision)"}


class LMResult(NamedTuple):
    x: jnp.ndarray
    cost: jnp.ndarray  #: 0.5 * sum(r^2)
    steps: jnp.ndarray
    status: jnp.ndarray
    residual: jnp.ndarray
    jacobian: jnp.ndarray


def _residual_and_jacobian(fun, x, args):
    jac, r = jax.jacfwd(lambda z: (fun(z, *args),) * 2, has_aux=True)(x)
    return r, jac


def levenberg_marquardt(fun: Callable, x0, lower, upper, args=(), max_steps: int = 100,
                        ftol: float = 1e-10, xtol: float = 1e-10, gtol: float = 1e-12) -> LMResult:
    """Minimise 0.5 ||fun(x, *args)||^2 subject to lower <= x <= upper.

    ``fun`` maps a (P,) vector to an (M,) residual vector.  Everything is
    traceable: call it inside ``jax.jit`` and ``jax.vmap``.
    """
    x0 = jnp.clip(x0, lower, upper)
    r0, j0 = _residual_and_jacobian(fun, x0, args)
    p = x0.shape[0]
    eye = jnp.eye(p, dtype=x0.dtype)

    def cond(s):
        return s[5] == RUNNING

    def body(s):
        x, r, jac, lam, nu, status, it = s
        cost = 0.5 * r @ r
        g = jac.T @ r
        a = jac.T @ jac
        frozen = ((x <= lower) & (g > 0)) | ((x >= upper) & (g < 0))
        free = ~frozen
        both = free[:, None] & free[None, :]
        diag = jnp.maximum(jnp.diagonal(a), 1e-30)
        m = jnp.where(both, a + lam * jnp.diag(diag), eye)
        step = jnp.linalg.solve(m, jnp.where(free, -g, 0.0))
        step = jnp.where(jnp.isfinite(step), step, 0.0)
        x_new = jnp.clip(x + step, lower, upper)
        step = x_new - x
        r_new, jac_new = _residual_and_jacobian(fun, x_new, args)
        cost_new = 0.5 * r_new @ r_new
        cost_new = jnp.where(jnp.isfinite(cost_new), cost_new, jnp.inf)
        predicted = -(g @ step) - 0.5 * step @ (a @ step)
        rho = (cost - cost_new) / jnp.maximum(predicted, 1e-300)
        accept = cost_new < cost
        # Nielsen's damping update
        lam_acc = lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        lam = jnp.where(accept, lam_acc, lam * nu)
        nu = jnp.where(accept, 2.0, nu * 2.0)
        x_out = jnp.where(accept, x_new, x)
        r_out = jnp.where(accept, r_new, r)
        jac_out = jnp.where(accept, jac_new, jac)
        g_free = jnp.where(free, jnp.abs(jac_out.T @ r_out), 0.0)
        small_f = accept & (cost - cost_new <= ftol * cost)
        small_x = accept & (jnp.linalg.norm(step) <= xtol * (jnp.linalg.norm(x) + xtol))
        small_g = jnp.max(g_free) <= gtol * jnp.maximum(1.0, 0.5 * r_out @ r_out)
        it = it + 1
        status = jnp.select(
            [small_g, small_f, small_x, lam > 1e16, it >= max_steps],
            [GTOL, FTOL, XTOL, STALLED, MAX_STEPS], RUNNING)
        return x_out, r_out, jac_out, lam, nu, status, it

    lam0 = 1e-3  # relative: the damping is scaled by diag(J^T J) (Marquardt 1963)
    init = (x0, r0, j0, jnp.asarray(lam0, x0.dtype), jnp.asarray(2.0, x0.dtype), jnp.asarray(RUNNING),
            jnp.asarray(0))
    x, r, jac, _, _, status, it = jax.lax.while_loop(cond, body, init)
    return LMResult(x, 0.5 * r @ r, it, status, r, jac)
