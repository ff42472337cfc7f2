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

import jax
import jax.numpy as jnp
from . import varpro
from .linalg import spd_inverse
from .lm import channel_sums_to_flat, jacobian_rows, normal_equations
from .problem import Spec, jacobian_groups, predict, residuals

#: a normal-matrix eigenvalue this small against the largest marks a combination the data cannot determine
CONDITION = 1e-8
#: correlations beyond this are reported
STRONG_CORRELATION = 0.995
#: added to the unit diagonal of the normalised normal matrix before inverting it: a relative floor on its
#: eigenvalues (the role of pinv's rcond)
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
    m = d["m"]
    if _projectable(spec):
        f, jtj = _projected_normal(spec, x, d)
        r = d["w"] * (f - d["y"])
        rss = jnp.sum(r * r)
    else:
        f = predict(spec, x, d)
        # one tangent per parameter, not per entry (jacobian_groups), as the solver's Jacobian
        groups = jacobian_groups(spec)
        r, _, jac_t = jacobian_rows(lambda z: (residuals(spec, z, d), ()), x, groups)
        # the normal equations of [r J] (lm.normal_equations); the values' error and count as sums of their own,
        # which XLA fuses with the model (as rows of the product, cook_torrance's summary measured 2.0-2.7 ms
        # against 1.7-1.8 ms)
        zz = normal_equations(jnp.concatenate([r[None], jac_t], axis=0), groups)
        rss, jtj = zz[0, 0], zz[1:, 1:]
    err = jnp.where(m > 0, f - d["y"], 0.0)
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


def _projectable(spec: Spec) -> bool:
    """Whether the model is affine in its projected parameters with one basis for all channels and something
    else to iterate on (:mod:`.varpro`): its normal matrix then comes from :func:`_projected_normal`."""
    return varpro.shared_basis(spec) and bool(varpro.split(spec).theta_idx)


def _projected_normal(spec: Spec, x, d):
    """The prediction f (N, C) and J'J (P, P) at x of a model f = B0 + sum_k a_k B_k (:mod:`.varpro`).

    The Jacobian's columns in channel c are the basis rows B_k (for a_k of channel c) and, for each shape
    parameter t_j, dB0/dt_j + sum_k a_kc dB_k/dt_j: linear combinations of the rows U = [B_k, dB0/dt_j,
    dB_k/dt_j], which one evaluation of the basis with the J shape tangents gives.  So every sum of J'J is a
    combination of the weighted sums S_c = sum_n w_nc^2 U U' (one product of the rows' pairs with w^2, as
    :func:`.varpro._gram`).  Measured on cook_torrance, 10,000 x 3 (jitted, median of 50): the summary through
    the full model's Jacobian (three tangents, then their (C, 4, N) products) takes 2.6 ms, this way 1.04 ms; J'J
    equal to 1e-15 for every such built-in model.
    """
    sp = varpro.split(spec)
    tidx = np.array(sp.theta_idx, int)
    k, nj, c = len(sp.affine), len(tidx), spec.n_channels
    a = jnp.stack([x[np.array(ix)] for ix in sp.affine_idx])  # (K, C)
    tangents = jnp.eye(nj, dtype=x.dtype)
    (b0, bt), (db0, dbt) = jax.vmap(lambda e: jax.jvp(lambda t: varpro.offset_and_basis(spec, t, d),
                                                      (x[tidx],), (e,)), out_axes=((None, None), 0))(tangents)
    u = jnp.concatenate([bt, db0, dbt.reshape(nj * k, -1)])  # (M, N): M = K + J + J K
    n_u = u.shape[0]
    pairs = [(i, j) for i in range(n_u) for j in range(i, n_u)]
    prod = jnp.stack([u[i] * u[j] for i, j in pairs]) @ (d["w"] ** 2)  # (pairs, C)
    at = np.zeros((n_u, n_u), int)
    for q, (i, j) in enumerate(pairs):
        at[i, j] = at[j, i] = q
    s = jnp.moveaxis(prod[at], -1, 0)  # (C, M, M)
    # the columns' coefficients on U, per channel: (C, K + J, M)
    lin = np.zeros((k + nj, n_u))
    lin[np.arange(k + nj), np.arange(k + nj)] = 1.0
    coef = jnp.broadcast_to(jnp.asarray(lin, x.dtype), (c, k + nj, n_u))
    rows = k + np.arange(nj)[:, None]
    cols = k + nj + np.arange(nj)[:, None] * k + np.arange(k)[None, :]  # dB_k/dt_j
    coef = coef.at[:, rows, cols].set(jnp.broadcast_to(a.T[:, None, :], (c, nj, k)))
    block = jnp.einsum("cpu,cuv,cqv->cpq", coef, s, coef)  # (C, K + J, K + J): each channel's J'J
    # each flat entry's local column and its channels (a colour entry: its own; a shape parameter: all)
    local = np.zeros(spec.layout.size, int)
    mask = np.zeros((spec.layout.size, c))
    for kk, idx in enumerate(sp.affine_idx):
        local[np.array(idx)] = kk
        mask[np.array(idx), np.arange(c)] = 1.0
    local[tidx] = k + np.arange(nj)
    mask[tidx] = 1.0
    jtj = channel_sums_to_flat(block, local, mask)
    f = b0[:, None] + sum(bt[kk][:, None] * a[kk][None, :] for kk in range(k))
    return f, jtj


def stderr_and_corr(s: dict) -> tuple[np.ndarray, np.ndarray]:
    """Standard errors (NaN on a bound, inf where the data do not depend on a parameter) and correlations; of
    one summary, or of a chunk's summaries stacked along leading axes (one numpy call for the chunk)."""
    cov = np.asarray(s["cov"])
    sd = np.sqrt(np.abs(np.diagonal(cov, axis1=-2, axis2=-1)))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / (sd[..., :, None] * sd[..., None, :])
    sd = np.where(np.asarray(s["col_ok"]), sd, np.inf)
    sd = np.where(np.asarray(s["at_bound"]), np.nan, sd)
    return sd, corr


def eigen(normal) -> tuple[np.ndarray, np.ndarray]:
    """``np.linalg.eigh`` of normal matrices (P, P), or stacked (..., P, P): a matrix that is not finite (a weight
    so large that its square overflows, 1 / sigma^2 of sigma 1e-300) gets NaN eigenvalues and unit vectors, so
    it names no combination, where LAPACK would raise for it and, in a batch's one call, for its whole chunk.  The
    result says why (:func:`~.api.result_of`: the loss is not finite)."""
    normal = np.asarray(normal)
    ok = np.all(np.isfinite(normal), axis=(-2, -1))
    if ok.all():
        return np.linalg.eigh(normal)
    unit = np.broadcast_to(np.eye(normal.shape[-1]), normal.shape)
    ev, vec = np.linalg.eigh(np.where(ok[..., None, None], normal, unit))
    return np.where(ok[..., None], ev, np.nan), vec


def identifiability_warnings(labels, s: dict, corr: np.ndarray, eig=None) -> list[str]:
    """Words for the parameters the data cannot determine, and for strong correlations.

    ``eig``: the eigen-decomposition (values, vectors) of ``s["normal"]`` where the caller took it already (a
    batch takes all of a chunk's in one call)."""
    if not np.all(np.isfinite(np.asarray(s["normal"]))):
        return []  # not a question of the data's design: the loss is not finite (result_of says so)
    out = []
    col_ok = np.asarray(s["col_ok"])
    bad = [lab for lab, ok in zip(labels, col_ok) if not ok]
    if bad:
        out.append(f"not identifiable from these samples (the data do not depend on them): {', '.join(bad)}")
    ev, vec = eigen(s["normal"]) if eig is None else eig
    for k in np.flatnonzero(ev < CONDITION * max(ev.max(initial=0.0), 1e-300)):
        names = [lab for lab, v in zip(labels, vec[:, k]) if abs(v) > 0.2 and lab not in bad]
        if len(names) > 1:
            out.append(f"not identifiable from these samples: only a combination of {', '.join(names)} is "
                       f"determined (normal matrix condition > {1 / CONDITION:.0e})")
    with np.errstate(invalid="ignore"):
        strong = np.isfinite(corr) & (np.abs(corr) > STRONG_CORRELATION)
    if strong.any():
        for i, j in zip(*np.nonzero(np.triu(strong, 1))):
            if labels[i] not in bad and labels[j] not in bad:
                out.append(f"{labels[i]} and {labels[j]} are strongly correlated (r = {corr[i, j]:+.4f})")
    return out
