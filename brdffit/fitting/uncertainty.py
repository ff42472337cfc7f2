"""Uncertainty at the optimum: Gauss-Newton covariance, bounds, identifiability, in one compiled call.

:func:`summary` is traceable (it runs inside the compiled, vmapped call of a
batch as well); :func:`identifiability_warnings` only turns its arrays into words.

The covariance is ``s^2 (J'J)^-1`` over the parameters not on a bound, in the
natural parameters, with ``s^2 = 1`` when the data carry sigmas and the
reduced chi-square otherwise.  Degeneracy is judged on every parameter, those
on a bound too: a parameter the data cannot determine often drifts to a
bound, and must be named all the same.
"""

from __future__ import annotations

import numpy as np

from .._deferred import jnp
from .linalg import spd_inverse
from .lm import jacobian_rows, normal_equations
from .problem import Spec, jacobian_groups, predict, residuals

#: a normal-matrix eigenvalue this small against the largest marks a combination the data cannot determine
CONDITION = 1e-8
#: correlations beyond this are reported
STRONG_CORRELATION = 0.995
#: added to the unit diagonal of the normalised normal matrix before inverting it (pinv's rcond of old)
RIDGE = 1e-14


def summary(spec: Spec, x, d, has_sigma):
    """Everything the result needs at x, as arrays (traceable, vmappable).

    Keys: ``rss`` (r.r), ``n_used``, ``rmse`` (of f - y over the fitted values),
    ``cov`` (P, P; NaN on rows of parameters at a bound), ``at_bound``, ``col_ok``
    (the data depend on the parameter), ``normal`` (the scale-normalised normal
    matrix, whose eigen-decomposition the host takes for the identifiability
    words: LAPACK stays out of the compiled code, see :mod:`.linalg`).
    """
    layout = spec.layout
    lo, hi = jnp.asarray(layout.lower), jnp.asarray(layout.upper)
    f = predict(spec, x, d)
    # one tangent per parameter, not per entry (jacobian_groups), as the solver's Jacobian
    groups = jacobian_groups(spec)
    r, _, jac_t = jacobian_rows(lambda z: (residuals(spec, z, d), ()), x, groups)
    m = d["m"]
    err = jnp.where(m > 0, f - d["y"], 0.0)
    # the normal equations of [r J] (lm.normal_equations); the values' error and count as sums of their own,
    # which XLA fuses with the model (as rows of the product, cook_torrance's summary measured 2.0-2.7 ms against
    # 1.7-1.8 ms)
    zz = normal_equations(jnp.concatenate([r[None], jac_t], axis=0), groups)
    rss, jtj = zz[0, 0], zz[1:, 1:]
    n_used = jnp.sum(m)
    span = hi - lo
    at_bound = (x <= lo + 1e-8 * span) | (x >= hi - 1e-8 * span)
    free = ~at_bound
    both = free[:, None] & free[None, :]
    dof = jnp.maximum(n_used - jnp.sum(free), 1.0)
    s2 = jnp.where(has_sigma, 1.0, rss / dof)
    scale = jnp.sqrt(jnp.maximum(jnp.diagonal(jtj), 1e-300))
    normal = jtj / jnp.outer(scale, scale)
    a = jnp.where(both, normal, jnp.eye(len(x), dtype=x.dtype))
    # a direction the data do not determine (pivot ~ 0) gets a huge variance, not pinv's silent 0
    inv = spd_inverse(a + RIDGE * jnp.eye(len(x), dtype=x.dtype)) / jnp.outer(scale, scale)
    cov = jnp.where(both, s2 * inv, jnp.nan)
    col = jnp.sqrt(jnp.maximum(jnp.diagonal(jtj), 0.0))
    col_ok = col > 1e-9 * jnp.maximum(jnp.max(col), 1e-300)
    rmse = jnp.sqrt(jnp.sum(err * err) / jnp.maximum(n_used, 1.0))
    return {"rss": rss, "n_used": n_used, "rmse": rmse, "cov": cov, "at_bound": at_bound, "col_ok": col_ok,
            "normal": normal}


def stderr_and_corr(s: dict) -> tuple[np.ndarray, np.ndarray]:
    """Standard errors (NaN on a bound, inf where the data do not depend on a parameter) and correlations."""
    cov = np.asarray(s["cov"])
    sd = np.sqrt(np.abs(np.diagonal(cov)))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sd, sd)
    sd = np.where(np.asarray(s["col_ok"]), sd, np.inf)
    sd[np.asarray(s["at_bound"])] = np.nan
    return sd, corr


def identifiability_warnings(labels, s: dict, corr: np.ndarray) -> list[str]:
    """Words for the parameters the data cannot determine, and for strong correlations."""
    out = []
    col_ok = np.asarray(s["col_ok"])
    bad = [lab for lab, ok in zip(labels, col_ok) if not ok]
    if bad:
        out.append(f"not identifiable from these samples (the data do not depend on them): {', '.join(bad)}")
    ev, vec = np.linalg.eigh(np.asarray(s["normal"]))
    for k in np.flatnonzero(ev < CONDITION * max(ev.max(initial=0.0), 1e-300)):
        names = [lab for lab, v in zip(labels, vec[:, k]) if abs(v) > 0.2 and lab not in bad]
        if len(names) > 1:
            out.append(f"not identifiable from these samples: only a combination of {', '.join(names)} is "
                       f"determined (normal matrix condition > {1 / CONDITION:.0e})")
    with np.errstate(invalid="ignore"):
        strong = np.triu(np.isfinite(corr) & (np.abs(corr) > STRONG_CORRELATION), 1)  # a few, or none
    for i, j in zip(*np.nonzero(strong)):
        if labels[i] not in bad and labels[j] not in bad:
            out.append(f"{labels[i]} and {labels[j]} are strongly correlated (r = {corr[i, j]:+.4f})")
    return out
