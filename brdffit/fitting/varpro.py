"""Variable projection: the colour parameters solved exactly for every trial of the others.

Golub and Pereyra 1973, "The differentiation of pseudo-inverses and nonlinear
least squares problems whose variables separate".  Where a model is affine in
some per-channel parameters (declared ``affine`` on the parameter: kd, f0,
ks, albedo...) and the loss keeps that (``wls``, ``cosine``), the model is
``f = B0(theta) + B(theta) c`` in each channel, with ``theta`` the remaining
parameters (roughness, anisotropy, exponents, and per-channel ones that are
not affine, such as a conductor's eta and k).  For each ``theta`` the optimal
``c`` of every channel is a tiny box-constrained linear least-squares problem,
solved exactly by enumerating its active sets, and Levenberg-Marquardt runs
over ``theta`` alone: 1-3 parameters instead of 7-10 for the usual models.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools

import numpy as np

import jax
import jax.numpy as jnp
from .linalg import cho_solve, cholesky
from .problem import LINEAR_LOSSES, Spec

#: 3^6: the bound patterns of at most six projected parameters are enumerated
MAX_PATTERNS = 729
#: scans of at most this many candidates run one candidate at a time (:func:`scan_costs`)
SCAN_ONE_BY_ONE = 64


@dataclasses.dataclass(frozen=True)
class Split:
    """Where the projected (affine, per-channel) and the iterated parameters live in the flat vector."""

    affine: tuple[str, ...]  #: names of the projected parameters
    affine_idx: tuple[tuple[int, ...], ...]  #: [k][channel] -> flat index
    theta_idx: tuple[int, ...]  #: flat indices of everything else, in order
    channel_theta: bool  #: some iterated parameter is per channel (the basis differs between channels)


@functools.lru_cache(maxsize=None)
def split(spec: Spec) -> Split:
    layout = spec.layout
    affine, affine_idx, theta_idx, channel_theta, i = [], [], [], False, 0
    for s, n in zip(spec.model.params, layout.sizes):
        if s.per_channel and s.affine:
            affine.append(s.name)
            affine_idx.append(tuple(range(i, i + n)))
        else:
            theta_idx.extend(range(i, i + n))
            channel_theta = channel_theta or (s.per_channel and spec.n_channels > 1)
        i += n
    return Split(tuple(affine), tuple(affine_idx), tuple(theta_idx), channel_theta)


def can_project(spec: Spec) -> bool:
    k = len(split(spec).affine)
    return spec.loss in LINEAR_LOSSES and 0 < k and 3**k <= MAX_PATTERNS


def shared_basis(spec: Spec) -> bool:
    """Whether the projection applies with one basis for every channel (no iterated parameter per channel):
    the case of the varpro solve, the scan's Gram form and the summary from the basis."""
    return can_project(spec) and not split(spec).channel_theta


def colour_bounds(spec: Spec) -> tuple[np.ndarray, np.ndarray]:
    names = split(spec).affine
    return (np.array([spec.model.spec(n).lower for n in names]), np.array([spec.model.spec(n).upper for n in names]))


def offset_and_basis(spec: Spec, theta, d):
    """The model at theta with the projected parameters at 0, and its derivative in each of them: the
    offset B0 (N[, C]) and the basis rows B (K, N[, C]) of f = B0 + sum_k c_k B_k; (N) and (K, N), shared by
    the channels, unless a parameter that is not projected is per channel (and there are several channels).

    f is affine in the projected parameters, so the basis is the forward derivative
    at 0: one evaluation carrying K tangents (the lobe's shape, D G, is computed once
    and shared), where K + 1 evaluations at unit vectors measured about twice the work.
    The tangents are mapped on the leading axis, so the rows come out as rows (no
    transpose of an N x K Jacobian).
    """
    sp = split(spec)
    layout, c = spec.layout, spec.n_channels
    k = len(sp.affine)
    x = jnp.zeros(layout.size, theta.dtype)
    if sp.theta_idx:
        x = x.at[np.array(sp.theta_idx)].set(theta)
    base = layout.unflatten(x)

    def f(cvec):
        p = dict(base)
        for j, name in enumerate(sp.affine):
            p[name] = jnp.broadcast_to(cvec[j], (c,)) if sp.channel_theta else cvec[j]
        return spec.model.eval_soa(p, d["ix"], d["iy"], d["iz"], d["ox"], d["oy"], d["oz"])

    zero = jnp.zeros(k, theta.dtype)
    b0, bt = jax.vmap(lambda t: jax.jvp(f, (zero,), (t,)), out_axes=(None, 0))(jnp.eye(k, dtype=theta.dtype))
    if not sp.channel_theta and b0.ndim == 2:  # one channel's own basis (a conductor's eta, k) is the shared one
        b0, bt = b0[:, 0], bt[..., 0]
    return b0, bt


def patterns(k: int) -> np.ndarray:
    """All assignments of each projected parameter to free (0), lower (1) or upper (2)."""
    return np.array(list(itertools.product((0, 1, 2), repeat=k)), dtype=np.int32)


def box_lstsq(gram, rhs, const, lo, hi, pats):
    """min_c c'Gc - 2 b'c + const over lo <= c <= hi, exactly, by enumerating active sets (small K).

    Every pattern fixes some parameters at a bound and solves for the rest; the
    feasible solution of least cost is the optimum, since the problem is convex
    and its optimum has some active set.
    """
    scale = jnp.sqrt(jnp.maximum(jnp.diagonal(gram), 1e-300))

    def solve(pat):
        free = pat == 0
        fixed = jnp.where(pat == 1, lo, hi)
        both = free[:, None] & free[None, :]
        g = jnp.where(both, gram, 0.0) / (scale[:, None] * scale[None, :])
        g = g + jnp.diag(jnp.where(free, 1e-12, 1.0))
        b = jnp.where(free, rhs - gram @ jnp.where(free, 0.0, fixed), 0.0) / scale
        c = jnp.where(free, cho_solve(cholesky(g), b) / scale, fixed)
        feasible = jnp.all(jnp.where(free, (c >= lo - 1e-12) & (c <= hi + 1e-12), True))
        cost = c @ gram @ c - 2.0 * rhs @ c + const
        return jnp.clip(c, lo, hi), jnp.where(feasible, cost, jnp.inf)

    cs, costs = jax.vmap(solve)(pats)
    return cs[jnp.argmin(costs)]


def with_columns(d: dict) -> dict:
    """The data with ``gcols`` (N, 2C) = [w^2, w^2 y] and ``gyy`` (C,) = sum w^2 y^2 added: the data's side
    of every sum of the normal equations, computed once per solve or scan instead of at every trial."""
    if "gcols" in d:
        return d
    w2 = d["w"] ** 2
    wy = w2 * d["y"]
    return {**d, "gcols": jnp.concatenate([w2, wy], axis=1), "gyy": jnp.sum(wy * d["y"], axis=0)}


def _gram(bt, b0, d):
    """Normal equations of the shared-basis projection: G (C, K, K), rhs (C, K), const (C,).

    ``bt`` (K, N) are the basis rows, ``b0`` (N,) the offset.  Every sum over
    samples that depends on theta comes out of one matrix product: the rows
    [B_a B_b, B_a B0, B0^2, B_a, B0] (N wide) times the data's columns
    [w^2, w^2 y] (N, 2C); sum w^2 y^2 is the data's alone.  On the CPU each
    separate reduction over N measures about as long as that whole product
    (0.07-0.1 ms at N = 10,240), and six of them would make the projection cost
    twice the model.  (Rows of ones and a column of w^2 y^2 as well, 10 x 3C,
    make the product 1.7 times the work.)
    """
    k = bt.shape[0]
    c = d["y"].shape[1]
    d = with_columns(d)
    pairs = [(a, b) for a in range(k) for b in range(a, k)]
    rows = jnp.concatenate([jnp.stack([bt[a] * bt[b] for a, b in pairs]), bt * b0, (b0 * b0)[None], bt, b0[None]])
    prod = rows @ d["gcols"]  # (pairs + 2K + 2, 2C)
    q = len(pairs)
    gq = prod[:q, :c]  # sum w2 B_a B_b
    gram = jnp.stack([jnp.stack([gq[pairs.index((min(a, b), max(a, b)))] for b in range(k)], 0)
                      for a in range(k)], 0)  # (K, K, C)
    rhs = prod[q + k + 1:q + 2 * k + 1, c:] - prod[q:q + k, :c]  # B'W(y - B0): (K, C)
    const = d["gyy"] - 2.0 * prod[q + 2 * k + 1, c:] + prod[q + k, :c]  # |y - B0|^2_W
    return jnp.moveaxis(gram, -1, 0), rhs.T, const


def project(spec: Spec, theta, d):
    """Optimal projected parameters (K, C) at theta, and the prediction f (N, C) they give."""
    lo, hi = (jnp.asarray(a) for a in colour_bounds(spec))
    b0, bt = offset_and_basis(spec, theta, d)
    k = bt.shape[0]
    pats = jnp.asarray(patterns(k))
    if b0.ndim == 1:  # one basis for every channel
        gram, rhs, const = _gram(bt, b0, d)
        cols = jax.vmap(lambda g, r, c0: box_lstsq(g, r, c0, lo, hi, pats))(gram, rhs, const)  # (C, K)
        # K products summed elementwise (they fuse with the residual), not an (N, K) x (K, C) matrix product
        return cols.T, b0[:, None] + sum(bt[j][:, None] * cols[None, :, j] for j in range(k))
    w2 = d["w"] ** 2
    t = d["y"] - b0
    gram = jnp.einsum("knc,lnc->ckl", bt * w2[None], bt)
    rhs = jnp.einsum("knc,nc->ck", bt, w2 * t)
    const = jnp.sum(w2 * t * t, axis=0)
    cols = jax.vmap(lambda g, r, c0: box_lstsq(g, r, c0, lo, hi, pats))(gram, rhs, const)  # (C, K)
    return cols.T, b0 + sum(bt[j] * cols[None, :, j] for j in range(k))


def scan_costs(spec: Spec, thetas, d):
    """Costs 1/2 r.r per channel (B, C) at many thetas (B, P_theta), projected parameters at their optimum.

    The same numbers as :func:`residuals` at each theta, computed in the Gram form
    c'Gc - 2 b'c + const (every sum over samples one matrix product, :func:`_gram`),
    one candidate after another (``lax.map``) when there are at most
    :data:`SCAN_ONE_BY_ONE`: measured on 48 candidates x 1,024 rows, 0.8-0.9 ms one
    at a time against 1.0-1.7 ms for a vmapped block of 64, and in a batch of 64
    sets 0.8 ms against 2.1 ms per set (one candidate's rows stay in cache).  More
    candidates run in vmapped blocks of 64: there the loop's cost per candidate
    makes one at a time up to 2x slower (512 candidates of ggx+ggx, 256 of ward).
    For a basis shared by all channels (no per-channel theta); :func:`residuals`
    serves the others.
    """
    lo, hi = (jnp.asarray(a) for a in colour_bounds(spec))
    pats = jnp.asarray(patterns(len(split(spec).affine)))
    d = with_columns(d)

    def one(t):
        b0, bt = offset_and_basis(spec, t, d)
        gram, rhs, const = _gram(bt, b0, d)
        cols = jax.vmap(lambda g, r, c0: box_lstsq(g, r, c0, lo, hi, pats))(gram, rhs, const)  # (C, K)
        cost = jnp.einsum("ck,ckl,cl->c", cols, gram, cols) - 2.0 * jnp.sum(rhs * cols, -1) + const
        return 0.5 * jnp.maximum(cost, 0.0)

    # few candidates (one shape parameter: 48) one at a time; many (a 2-4 parameter grid: 256-512) in vmapped
    # blocks of 64, where a loop's per-candidate cost measured up to 2x slower (ggx+ggx, ward)
    return jax.lax.map(one, thetas) if thetas.shape[0] <= SCAN_ONE_BY_ONE else jax.lax.map(one, thetas, batch_size=64)


def assemble(spec: Spec, theta, cols):
    """The flat parameter vector from theta and the projected parameters (K, C)."""
    sp = split(spec)
    x = jnp.zeros(spec.layout.size, cols.dtype)
    if sp.theta_idx:
        x = x.at[np.array(sp.theta_idx)].set(theta)
    for k, idx in enumerate(sp.affine_idx):
        x = x.at[np.array(idx)].set(cols[k])
    return x


def residuals(spec: Spec, theta, d):
    """The weighted residuals (flat, N * C) at theta with the projected parameters at their optimum."""
    return residuals_and_colours(spec, theta, d)[0].ravel()


def residuals_and_colours(spec: Spec, theta, d):
    """The weighted residuals (N, C) and the projected parameters (K, C) they are optimal for.

    Not flattened: the solve's sums of products (:func:`~.lm.normal_equations`) then take them as they are.
    Flattened, in a module exported with a symbolic sample axis (:mod:`brdffit.aot`), XLA writes the residuals
    and their tangent out and reads them back for each sum: cook_torrance's evaluation (10,000 x 3) measures
    18-25% slower than traced; not flattened, exported and traced run alike, and as fast as the traced flat one.
    """
    cols, f = project(spec, theta, d)
    return d["w"] * (f - d["y"]), cols
