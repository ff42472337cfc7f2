"""Fitting engine: losses, the solvers of the stack behind one result type, uncertainty, batches.

The default solver (``auto``) is variable projection (Golub and Pereyra 1973,
"The differentiation of pseudo-inverses and nonlinear least squares problems
whose variables separate") when the model is affine in its colour parameters
and the loss keeps that structure (``wls``, ``cosine``): for each trial of the
few shared shape parameters (roughness, anisotropy, exponent) the colour
parameters of every channel are solved exactly, within their bounds, by a
tiny box-constrained linear least-squares problem, and Levenberg-Marquardt
runs only over the shape parameters (1-3 of them instead of 7-10).  Other
models and losses run the same Levenberg-Marquardt over all parameters
(``lm``).  Every backend of the stack is available by name; all return a
:class:`FitResult`.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import time
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .errors import BrdfError
from .io import check_enough_samples
from .aot import cached
from .lm import MESSAGES, levenberg_marquardt
from .models import Model, get_model, is_builtin
from .params import Layout
from .samples import SampleSet

LOSSES = {
    "wls": "weighted least squares, (f - y) / sigma (unweighted when the data have no sigma)",
    "cosine": "cosine-weighted error (f - y) cos(theta_i) / sigma (Ngan et al. 2005)",
    "log": "log error log(1 + f cos theta_i) - log(1 + y cos theta_i) (Low et al. 2012)",
    "cbrt": "cube-root error (f cos theta_i + 1e-3)^(1/3) - (y cos theta_i + 1e-3)^(1/3)",
    "huber": "Huber loss of the weighted residual (robust to outliers)",
    "cauchy": "Cauchy (Lorentzian) loss of the weighted residual (robust to gross outliers)",
}
LINEAR_LOSSES = ("wls", "cosine")

OPTIMIZERS = {
    "auto": "variable projection where the model allows it, else lm",
    "varpro": "variable projection: exact bounded linear solve of colour params + LM on shape params",
    "lm": "brdffit's box-constrained Levenberg-Marquardt over all parameters (jitted)",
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
_MAX_PATTERNS = 729  # 3^6: variable projection enumerates the bound patterns of the colour parameters


# --- the problem: padded struct-of-arrays data ------------------------------------------------
def _bucket(n: int) -> int:
    """Pad sizes to a few shapes (at most 25% waste) so that repeated fits reuse compiled code."""
    if n <= 256:
        return 256
    p = 2 ** math.floor(math.log2(n))
    for f in (1.0, 1.25, 1.5, 1.75, 2.0):
        if n <= f * p:
            return int(f * p)
    return 2 * p


def prepare_data(samples: SampleSet, loss: str, n_pad: int | None = None, use_weights: bool = True) -> dict:
    """Struct-of-arrays data for the residual, padded to ``n_pad`` rows with zero weight."""
    n, c = samples.n, samples.n_channels
    n_pad = n_pad or _bucket(n)
    w = samples.mask.astype(float)
    if samples.sigma is not None:
        w = w / np.where(samples.sigma > 0, samples.sigma, np.inf)
    if use_weights and samples.weights is not None:
        w = w * np.sqrt(samples.weights)[:, None]
    y = np.where(samples.mask, samples.values, 0.0)
    cos_i = np.clip(samples.wi[:, 2], 0.0, 1.0)
    if loss == "cosine":
        w = w * cos_i[:, None]

    def pad(a, value=0.0):
        out = np.full((n_pad,) + a.shape[1:], value, float)
        out[:n] = a
        return out

    return {
        "ix": pad(samples.wi[:, 0]), "iy": pad(samples.wi[:, 1]), "iz": pad(samples.wi[:, 2], 1.0),
        "ox": pad(samples.wo[:, 0]), "oy": pad(samples.wo[:, 1]), "oz": pad(samples.wo[:, 2], 1.0),
        "y": pad(y), "w": pad(w), "cos_i": pad(cos_i),
    }


@dataclasses.dataclass(frozen=True)
class Spec:
    """Everything static about a fit: what jitted functions are specialised on."""

    model: Model
    n_channels: int
    loss: str = "wls"
    loss_scale: float = 1.0

    @property
    def layout(self) -> Layout:
        return Layout(self.model, self.n_channels)


def predict(spec: Spec, x, d):
    """Model values (N, C) at the data's directions for the flat parameter vector x."""
    p = spec.layout.unflatten(x)
    f = spec.model.eval_soa(p, d["ix"], d["iy"], d["iz"], d["ox"], d["oy"], d["oz"])
    return jnp.broadcast_to(f, d["y"].shape)


def _robust(r, loss, scale):
    """Residual whose square is 2 rho(r): Huber and Cauchy as least-squares residuals."""
    a = jnp.abs(r) / scale
    if loss == "huber":
        big = a > 1.0
        return jnp.where(big, jnp.sign(r) * scale * jnp.sqrt(jnp.where(big, 2.0 * a - 1.0, 1.0)), r)
    if loss == "cauchy":
        small = a < 1e-8
        return jnp.where(small, r, jnp.sign(r) * scale * jnp.sqrt(jnp.log1p(jnp.where(small, 1.0, a * a))))
    return r


def residuals_from_prediction(spec: Spec, f, d):
    """The loss's residual vector (flattened, N * C) from model values f (N, C)."""
    y, w, c = d["y"], d["w"], d["cos_i"][:, None]
    if spec.loss == "log":
        e = jnp.log1p(jnp.maximum(f, 0.0) * c) - jnp.log1p(jnp.maximum(y, -0.99) * c)
    elif spec.loss == "cbrt":
        e = jnp.cbrt(jnp.maximum(f, 0.0) * c + 1e-3) - jnp.cbrt(jnp.maximum(y, 0.0) * c + 1e-3)
    else:
        e = f - y
    return _robust(w * e, spec.loss, spec.loss_scale).ravel()


def residuals(spec: Spec, x, d):
    return residuals_from_prediction(spec, predict(spec, x, d), d)


# --- variable projection ------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class _Split:
    """Indices of colour (linear) and shape parameters in the flat vector."""

    colour_params: tuple[str, ...]
    shape_idx: tuple[int, ...]
    colour_idx: tuple[tuple[int, ...], ...]  # [k][channel] -> flat index


def _split(spec: Spec) -> _Split:
    layout, c = spec.layout, spec.n_channels
    shape_idx, colour_idx, names, i = [], [], [], 0
    for s, n in zip(spec.model.params, layout.sizes):
        if s.per_channel:
            colour_idx.append(tuple(range(i, i + n)))
            names.append(s.name)
        else:
            shape_idx.append(i)
        i += n
    return _Split(tuple(names), tuple(shape_idx), tuple(colour_idx))


def can_project(spec: Spec) -> bool:
    k = len(_split(spec).colour_params)
    return spec.model.linear_colour and spec.loss in LINEAR_LOSSES and 0 < k and 3**k <= _MAX_PATTERNS


def _basis(spec: Spec, theta, d):
    """B0 (N,) and B (N, K): f = B0 + B c for every channel, at shape parameters theta."""
    sp = _split(spec)
    k = len(sp.colour_params)
    shape_names = [s.name for s in spec.model.params if not s.per_channel]
    shape = {n: theta[j] for j, n in enumerate(shape_names)}
    colours = jnp.concatenate([jnp.zeros((1, k)), jnp.eye(k)])  # (K+1, K)

    def one(cvec):
        p = {**shape, **{n: cvec[j] for j, n in enumerate(sp.colour_params)}}
        return spec.model.eval_soa(p, d["ix"], d["iy"], d["iz"], d["ox"], d["oy"], d["oz"])

    vals = jax.vmap(one)(colours)  # (K+1, N)
    return vals[0], (vals[1:] - vals[0]).T


def _patterns(k: int) -> np.ndarray:
    """All assignments of each colour parameter to free (0), lower (1) or upper (2)."""
    return np.array(list(itertools.product((0, 1, 2), repeat=k)), dtype=np.int32)


def _spd_solve(a, b):
    """Solve a x = b for a small symmetric positive definite a by an unrolled Cholesky.

    K is static and at most 6 here; unrolled elementwise arithmetic fuses with the rest of the
    step, where a batched LAPACK call per pattern and channel measured slower on the CPU.
    """
    k = a.shape[-1]
    chol = [[None] * k for _ in range(k)]
    for i in range(k):
        for j in range(i + 1):
            v = a[i, j] - sum(chol[i][m] * chol[j][m] for m in range(j))
            chol[i][j] = jnp.sqrt(jnp.maximum(v, 1e-300)) if i == j else v / chol[j][j]
    y = []
    for i in range(k):
        y.append((b[i] - sum(chol[i][m] * y[m] for m in range(i))) / chol[i][i])
    x = [None] * k
    for i in reversed(range(k)):
        x[i] = (y[i] - sum(chol[m][i] * x[m] for m in range(i + 1, k))) / chol[i][i]
    return jnp.stack(x)


def _box_lstsq(gram, rhs, const, lo, hi, patterns):
    """min_c c'Gc - 2 b'c + const over lo <= c <= hi, exactly, by enumerating active sets (small K)."""
    scale = jnp.sqrt(jnp.maximum(jnp.diagonal(gram), 1e-300))

    def solve(pat):
        free = pat == 0
        fixed = jnp.where(pat == 1, lo, hi)
        both = free[:, None] & free[None, :]
        g = jnp.where(both, gram, 0.0) / (scale[:, None] * scale[None, :])
        g = g + jnp.diag(jnp.where(free, 1e-12, 1.0))
        b = jnp.where(free, rhs - gram @ jnp.where(free, 0.0, fixed), 0.0) / scale
        c = jnp.where(free, _spd_solve(g, b) / scale, fixed)
        feasible = jnp.all(jnp.where(free, (c >= lo - 1e-12) & (c <= hi + 1e-12), True))
        cost = c @ gram @ c - 2.0 * rhs @ c + const
        return jnp.clip(c, lo, hi), jnp.where(feasible, cost, jnp.inf)

    cs, costs = jax.vmap(solve)(patterns)
    return cs[jnp.argmin(costs)]


def project_colours(spec: Spec, theta, d, lo_c, hi_c):
    """Optimal colour parameters (K, C) for shape params theta; also returns B0 and B."""
    b0, b = _basis(spec, theta, d)
    w2 = d["w"] ** 2  # (N, C)
    t = d["y"] - b0[:, None]
    k = b.shape[1]
    # the sums over samples as matrix products: (N, K*K)' (N, C), (N, K)' (N, C)
    gram = ((b[:, :, None] * b[:, None, :]).reshape(-1, k * k).T @ w2).T.reshape(-1, k, k)
    rhs = (b.T @ (w2 * t)).T
    const = jnp.sum(w2 * t * t, axis=0)
    pats = jnp.asarray(_patterns(b.shape[1]))
    cols = jax.vmap(lambda g, r, c0: _box_lstsq(g, r, c0, lo_c, hi_c, pats))(gram, rhs, const)  # (C, K)
    return cols.T, b0, b


def _assemble(spec: Spec, theta, cols):
    sp = _split(spec)
    x = jnp.zeros(spec.layout.size)
    x = x.at[jnp.array(sp.shape_idx, dtype=int)].set(theta) if sp.shape_idx else x
    for k, idx in enumerate(sp.colour_idx):
        x = x.at[jnp.array(idx)].set(cols[k])
    return x


def _colour_bounds(spec: Spec):
    sp = _split(spec)
    lo = np.array([spec.model.spec(n).lower for n in sp.colour_params])
    hi = np.array([spec.model.spec(n).upper for n in sp.colour_params])
    return lo, hi


def varpro_residuals(spec: Spec, theta, d):
    lo_c, hi_c = _colour_bounds(spec)
    cols, b0, b = project_colours(spec, theta, d, lo_c, hi_c)
    f = b0[:, None] + b @ cols
    return (d["w"] * (f - d["y"])).ravel()


# --- the jitted solvers (cached per spec and shape) -----------------------------------------------
@functools.lru_cache(maxsize=None)
def _solver(spec: Spec, method: str, max_steps: int, batched: bool, starts: bool):
    """A jitted solve: (x0 or theta0, data) -> (x, cost, steps, status); vmapped over starts/batch."""
    layout = spec.layout
    lo, hi = layout.lower, layout.upper
    sp = _split(spec)

    if method == "varpro" and sp.shape_idx:
        idx = np.array(sp.shape_idx)
        lo_t, hi_t = lo[idx], hi[idx]
        lo_c, hi_c = _colour_bounds(spec)

        def solve(x0, d):
            res = levenberg_marquardt(lambda t, d: varpro_residuals(spec, t, d), x0[idx], lo_t, hi_t, (d,),
                                      max_steps=max_steps)
            cols, _, _ = project_colours(spec, res.x, d, lo_c, hi_c)
            return _assemble(spec, res.x, cols), res.cost, res.steps, res.status
    elif method == "varpro":  # no shape parameters: the linear solve is the whole fit
        lo_c, hi_c = _colour_bounds(spec)

        def solve(x0, d):
            cols, _, _ = project_colours(spec, jnp.zeros(0), d, lo_c, hi_c)
            x = _assemble(spec, jnp.zeros(0), cols)
            r = residuals(spec, x, d)
            return x, 0.5 * r @ r, jnp.asarray(1), jnp.asarray(1)
    else:
        shape = np.zeros(layout.size, bool)
        shape[list(sp.shape_idx)] = True

        def solve(x0, d):
            fun = lambda x, d: residuals(spec, x, d)  # noqa: E731
            x0 = jnp.clip(x0, lo, hi)
            res = levenberg_marquardt(fun, x0, lo, hi, (d,), max_steps=max_steps)
            if not (shape.any() and not shape.all()):
                return res.x, res.cost, res.steps, res.status
            # and a continuation from the same start: first move the lobe with the colours pinned (equal
            # bounds freeze them), then everything.  Each of the two paths alone was measured to end in a
            # false minimum on some data (the direct one on a conductor's eta and k, the continuation on
            # cook_torrance from its defaults); both run, the better is kept.
            pre = levenberg_marquardt(fun, x0, jnp.where(shape, lo, x0), jnp.where(shape, hi, x0), (d,),
                                      max_steps=max_steps)
            alt = levenberg_marquardt(fun, pre.x, lo, hi, (d,), max_steps=max_steps)
            take = alt.cost < res.cost
            pick = lambda a, b: jnp.where(take, a, b)  # noqa: E731
            return (pick(alt.x, res.x), pick(alt.cost, res.cost), res.steps + pre.steps + alt.steps,
                    pick(alt.status, res.status))

    fn = solve
    if starts:
        fn = jax.vmap(fn, in_axes=(0, None))
    if batched:
        fn = jax.vmap(fn, in_axes=(0, 0))
    # batches may arrive sharded over devices: those are traced as usual, not exported
    return cached(f"solve/{_name(spec)}/{method}/{max_steps}/{starts}", jax.jit(fn),
                  enabled=is_builtin(spec.model) and not batched)


def _name(spec: Spec) -> str:
    return f"{spec.model.name}/{spec.n_channels}/{spec.loss}/{spec.loss_scale!r}"


@functools.lru_cache(maxsize=None)
def _jac_fn(spec: Spec):
    """(r.r, J'J, prediction) at x: one compiled call; the (M, P) Jacobian never leaves it."""
    def run(x, d):
        f = predict(spec, x, d)
        r = residuals_from_prediction(spec, f, d)
        jac = jax.jacfwd(lambda z: residuals(spec, z, d))(x)
        return r @ r, jac.T @ jac, f

    return cached(f"jac/{_name(spec)}", jax.jit(run), enabled=is_builtin(spec.model))


@functools.lru_cache(maxsize=None)
def _scan_fn(spec: Spec, project: bool):
    """Costs of many candidate vectors at once (for the initial guess)."""
    idx = np.array(_split(spec).shape_idx, dtype=int)

    def one(x, d):
        r = varpro_residuals(spec, x[idx], d) if project else residuals(spec, x, d)
        return 0.5 * r @ r

    return cached(f"scan/{_name(spec)}/{project}", jax.jit(jax.vmap(one, in_axes=(0, None))),
                  enabled=is_builtin(spec.model))


# --- initial guess and space-filling starts -------------------------------------------------------
def _to_unit(layout: Layout, x):
    """Map parameters to [0, 1] (log scale for log-scale parameters)."""
    lo, hi, lg = layout.lower, layout.upper, layout.log_scale
    llo = np.log(np.maximum(lo, hi * 1e-8))
    return np.where(lg, (np.log(np.maximum(x, np.exp(llo))) - llo) / (np.log(hi) - llo), (x - lo) / (hi - lo))


def _from_unit(layout: Layout, u):
    lo, hi, lg = layout.lower, layout.upper, layout.log_scale
    llo = np.log(np.maximum(lo, hi * 1e-8))
    x = np.where(lg, np.exp(llo + u * (np.log(hi) - llo)), lo + u * (hi - lo))
    return np.clip(x, lo, hi)


_PRIMES = (2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47, 53, 59, 61, 67, 71, 73, 79, 83, 89, 97)


@functools.lru_cache(maxsize=64)
def _design(n: int, dim: int, seed: int) -> np.ndarray:
    """n space-filling points in [0, 1)^dim: a Halton sequence with a random shift (Cranley-Patterson).

    Written here rather than taken from scipy.stats.qmc: importing scipy.stats costs more
    (0.5-2.7 s measured here) than a cold CLI fit has to spend.  Beyond 25 dimensions the
    remaining coordinates are random.
    """
    rng = np.random.default_rng(seed)
    out = rng.random((n, dim))
    idx = np.arange(1, n + 1)
    for j in range(min(dim, len(_PRIMES))):
        b, f, r, k = _PRIMES[j], 1.0, np.zeros(n), idx.copy()
        while np.any(k > 0):
            f /= b
            r += f * (k % b)
            k //= b
        out[:, j] = (r + rng.random()) % 1.0
    return out


DIFFUSE_NAMES = ("kd", "albedo", "rd")


def _diffuse_mask(spec: Spec) -> np.ndarray:
    """Flat entries of the colour parameters named kd/albedo/rd (the diffuse floor)."""
    return np.concatenate([np.full(n, s.per_channel and s.name.split(".")[-1] in DIFFUSE_NAMES)
                           for s, n in zip(spec.model.params, spec.layout.sizes)])


def initial_guess(spec: Spec, samples: SampleSet, d: Mapping, seed: int = 0) -> np.ndarray:
    """Data-driven start: diffuse level from the darkest samples, lobe shape from a coarse scan.

    Colour parameters named kd/albedo/rd start at pi times the 10th percentile of
    each channel (the floor a diffuse term explains); the shape parameters are
    chosen from 32 space-filling candidates by their cost, with the colours
    solved exactly where variable projection applies (else at their defaults).
    This finds the lobe width from the peak without model-specific rules.
    """
    layout = spec.layout
    x = layout.default.copy()
    diffuse = _diffuse_mask(spec)
    if diffuse.any():
        vals = np.where(samples.mask, samples.values, np.nan)
        floor = np.nan_to_num(np.nanpercentile(vals, 10, axis=0) * math.pi, nan=0.5)
        x[diffuse] = np.clip(np.tile(floor, diffuse.sum() // spec.n_channels), layout.lower[diffuse],
                             layout.upper[diffuse])
    sp = _split(spec)
    project = can_project(spec)
    idx = np.array(sp.shape_idx, dtype=int)  # with projection, colours are solved for every candidate
    if idx.size == 0:
        return x
    n_cand = 32
    cands = np.repeat(x[None], n_cand, axis=0)
    unit = np.tile(_to_unit(layout, x), (n_cand - 1, 1))
    unit[:, idx] = _design(n_cand - 1, len(idx), seed)
    cands[1:, idx] = _from_unit(layout, unit)[:, idx]
    # the scan needs the lobe's position and width, not every sample: a fixed-size subsample
    # (evenly strided, so the shape is the same for every data set and nothing recompiles)
    # (slicing the host arrays: indexing device arrays costs a dispatch per array)
    n = d["y"].shape[0]
    sub = {k: jnp.asarray(np.asarray(v)[:: max(1, n // 1024)][:1024] if n > 1024 else v) for k, v in d.items()}
    costs = np.asarray(_scan_fn(spec, can_project(spec))(jnp.asarray(cands), sub))
    costs = np.where(np.isfinite(costs), costs, np.inf)
    return cands[int(np.argmin(costs))]


def space_filling_starts(spec: Spec, first: np.ndarray, k: int, seed: int) -> np.ndarray:
    """``k`` starts: ``first`` then a shifted Halton design over the box (log scale where marked)."""
    if k <= 1:
        return first[None]
    u = _design(k - 1, spec.layout.size, seed + 1)
    return np.concatenate([first[None], _from_unit(spec.layout, u)])


# --- results ----------------------------------------------------------------------------------------
@dataclasses.dataclass
class FitResult:
    """What every backend returns."""

    model: str
    params: dict
    stderr: dict
    x: np.ndarray
    cov: np.ndarray
    corr: np.ndarray
    labels: tuple
    loss: float
    rmse: float
    n_samples: int
    n_residuals: int
    optimizer: str
    loss_name: str
    seconds: float
    converged: bool
    iterations: int
    message: str
    channels: tuple
    at_bound: list
    warnings: list
    aic: float
    bic: float
    starts: int = 1
    extra: dict = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict:
        def clean(v):
            if isinstance(v, float) and not math.isfinite(v):
                return None
            if isinstance(v, list):
                return [clean(a) for a in v]
            return v

        return {
            "model": self.model, "params": self.params,
            "stderr": {k: clean(v) for k, v in self.stderr.items()},
            "channels": list(self.channels), "loss": self.loss, "loss_name": self.loss_name, "rmse": self.rmse,
            "n_samples": self.n_samples, "n_residuals": self.n_residuals, "optimizer": self.optimizer,
            "seconds": self.seconds, "converged": self.converged, "iterations": self.iterations,
            "message": self.message, "starts": self.starts, "aic": self.aic, "bic": self.bic,
            "at_bound": self.at_bound, "warnings": self.warnings, "labels": list(self.labels),
            "x": [float(v) for v in self.x],
            "correlation": [[clean(float(v)) for v in row] for row in self.corr],
            **self.extra,
        }


def _uncertainty(spec: Spec, x, rr, jtj, n_used, has_sigma):
    """Gauss-Newton covariance at the optimum, in the natural parameters."""
    lo, hi = spec.layout.lower, spec.layout.upper
    span = hi - lo
    at_bound = (x <= lo + 1e-8 * span) | (x >= hi - 1e-8 * span)
    free = ~at_bound
    p = len(x)
    cov = np.full((p, p), np.nan)
    a = jtj[np.ix_(free, free)]
    dof = max(n_used - int(free.sum()), 1)
    s2 = 1.0 if has_sigma else float(rr) / dof
    scale = np.sqrt(np.maximum(np.diagonal(a), 1e-300))
    an = a / np.outer(scale, scale)
    inv = np.linalg.pinv(an, rcond=1e-14) / np.outer(scale, scale)
    cov[np.ix_(free, free)] = s2 * inv
    # degeneracy is judged on every parameter, those on a bound too: a parameter the data cannot
    # determine often drifts to a bound, and must be named all the same
    full = np.sqrt(np.maximum(np.diagonal(jtj), 1e-300))
    eig = np.linalg.eigh(jtj / np.outer(full, full))
    return cov, at_bound, eig


def _identifiability(labels, free, cov, eig, jac_col_ok):
    out = []
    bad = [lab for lab, ok in zip(labels, jac_col_ok) if not ok]
    if bad:
        out.append(f"not identifiable from these samples (the data do not depend on them): {', '.join(bad)}")
    ev, vec = eig
    for k in np.flatnonzero(ev < 1e-8 * max(ev.max(initial=0.0), 1e-300)):
        names = [lab for lab, v in zip(labels, vec[:, k]) if abs(v) > 0.2 and lab not in bad]
        if len(names) > 1:
            out.append(f"not identifiable from these samples: only a combination of {', '.join(names)} is "
                       f"determined (normal matrix condition > 1e8)")
    sd = np.sqrt(np.abs(np.diagonal(cov)))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sd, sd)
    for i, j in zip(*np.triu_indices(len(labels), 1)):
        if np.isfinite(corr[i, j]) and abs(corr[i, j]) > 0.995 and labels[i] not in bad and labels[j] not in bad:
            out.append(f"{labels[i]} and {labels[j]} are strongly correlated (r = {corr[i, j]:+.4f})")
    return out, corr


def _finish(spec: Spec, samples: SampleSet, d, x, steps, status, optimizer, seconds, starts, extra=None):
    layout = spec.layout
    has_sigma = samples.sigma is not None
    n_used = int(samples.mask.sum())
    rss, jtj, f = (np.asarray(a) for a in _jac_fn(spec)(jnp.asarray(x), d))
    rss = float(rss)
    cov, at_bound, ev = _uncertainty(spec, x, rss, jtj, n_used, has_sigma)
    col = np.sqrt(np.maximum(np.diagonal(jtj), 0.0))
    col_ok = col > 1e-9 * max(col.max(), 1e-300)
    labels = layout.labels
    warns, corr = _identifiability(labels, ~at_bound, cov, ev, col_ok)
    dof = max(n_used - len(x), 1)
    if has_sigma and spec.loss in LINEAR_LOSSES and rss / dof > 10:
        warns.append(f"the fit does not explain the data within their sigmas (reduced chi-square {rss / dof:.3g}): "
                     f"a false minimum (try --starts 16), outliers (try --loss huber), a model that does not fit, "
                     f"or sigmas too small")
    sd = np.sqrt(np.abs(np.diagonal(cov)))
    sd = np.where(col_ok, sd, np.inf)
    sd[at_bound] = np.nan
    f = f[: samples.n]
    err = np.where(samples.mask, f - samples.values, 0.0)
    rmse = float(np.sqrt(np.sum(err**2) / max(n_used, 1)))
    p = len(x)
    loglik_term = n_used * math.log(max(rss, 1e-300) / n_used)
    status = int(status)
    if optimizer in ("lm", "varpro"):
        converged = status in (1, 2, 3, 5)
        msg = MESSAGES.get(status, "did not converge")
    else:
        converged = status > 0
        msg = "converged (backend reports success)" if converged else "did not converge (backend's report)"
    return FitResult(
        model=spec.model.name, params=layout.to_json(x), stderr=layout.to_json(sd), x=np.asarray(x), cov=cov,
        corr=corr, labels=labels, loss=rss / max(n_used, 1), rmse=rmse, n_samples=samples.n, n_residuals=n_used,
        optimizer=optimizer, loss_name=spec.loss, seconds=seconds, converged=bool(converged),
        iterations=int(steps), message=msg, channels=samples.channels,
        at_bound=[lab for lab, b in zip(labels, at_bound) if b], warnings=warns,
        aic=loglik_term + 2 * p, bic=loglik_term + p * math.log(max(n_used, 1)), starts=starts, extra=extra or {})


# --- the public entry points ---------------------------------------------------------------------
def _check(samples: SampleSet, model: Model, loss: str, optimizer: str, starts: int, n_channels: int):
    if loss not in LOSSES:
        raise BrdfError(f"unknown loss '{loss}' (known: {', '.join(LOSSES)})")
    if optimizer not in OPTIMIZERS:
        raise BrdfError(f"unknown optimizer '{optimizer}' (known: {', '.join(OPTIMIZERS)})")
    if starts < 1:
        raise BrdfError(f"--starts must be at least 1, not {starts}")
    check_enough_samples(samples, model, Layout(model, n_channels).size)


def fit(samples: SampleSet, model: str | Model, optimizer: str = "auto", loss: str = "wls", starts: int = 1,
        x0: Mapping | None = None, seed: int = 0, max_steps: int = 200, loss_scale: float | None = None,
        use_weights: bool = True) -> FitResult:
    """Fit ``model`` to ``samples``; returns a :class:`FitResult`.

    ``starts > 1`` runs a multi-start: the data-driven guess plus a randomly
    shifted Halton design over the parameter box, solved as one vmapped batch;
    the best is kept.  ``x0`` (a parameter dict) replaces the data-driven guess.
    """
    model = get_model(model)
    c = samples.n_channels
    _check(samples, model, loss, optimizer, starts, c)
    if loss_scale is None:
        loss_scale = 1.345 if samples.sigma is not None else _default_scale(samples)
    spec = Spec(model, c, loss, float(loss_scale))
    method = optimizer
    if optimizer == "auto":
        method = "varpro" if can_project(spec) else "lm"
    if method == "varpro" and not can_project(spec):
        raise BrdfError(f"optimizer 'varpro' needs a model affine in its colour parameters and loss wls or cosine "
                        f"('{model.name}' with loss '{loss}' is not)")
    t0 = time.perf_counter()
    d_host = prepare_data(samples, loss, use_weights=use_weights)
    d = {k: jnp.asarray(v) for k, v in d_host.items()}
    layout = spec.layout
    if x0 is not None:
        from .params import broadcast_channels

        first = layout.flatten({k: np.asarray(v) for k, v in broadcast_channels(
            model, {**model.defaults(), **x0}, c).items()})
        first = np.clip(first, layout.lower, layout.upper)
    else:
        first = initial_guess(spec, samples, d_host, seed)
    x_starts = space_filling_starts(spec, first, starts, seed)
    if method in ("varpro", "lm"):
        solve = _solver(spec, method, max_steps, False, True)
        xs, costs, steps, status = (np.asarray(a) for a in solve(jnp.asarray(x_starts), d))
        costs = np.where(np.isfinite(costs), costs, np.inf)
        best = int(np.argmin(costs))
        x, n_steps, st = xs[best], steps[best], status[best]
        extra = {"start_costs": [float(v) for v in costs]} if starts > 1 else {}
    else:
        from . import backends

        best_cost, x, n_steps, st = np.inf, first, 0, 0
        for xs0 in x_starts:
            xi, ci, ni, si = backends.run(method, spec, xs0, d, max_steps)
            n_steps += ni
            if ci < best_cost:
                best_cost, x, st = ci, xi, si
        extra = {}
    seconds = time.perf_counter() - t0
    return _finish(spec, samples, d, np.asarray(x), n_steps, st, method, seconds, starts, extra)


def _default_scale(samples: SampleSet) -> float:
    """Robust-loss scale without sigmas: 1.345 x the MAD-based spread of the values around their median."""
    v = samples.values[samples.mask]
    mad = np.median(np.abs(v - np.median(v))) * 1.4826
    return float(1.345 * max(mad * 0.05, 1e-6))


def compare(samples: SampleSet, models: Sequence[str], **kw) -> list[FitResult]:
    """Fit several models; sorted by BIC (best first)."""
    return sorted((fit(samples, m, **kw) for m in models), key=lambda r: r.bic)


def fit_batch(sets: Sequence[SampleSet], model: str | Model, loss: str = "wls", max_steps: int = 200,
              chunk: int = 64, progress: bool = True, shard: bool = True) -> list[FitResult]:
    """Fit many sample sets with one compiled, vmapped solve (data-driven starts).

    All sets must have the same channel count.  Sets are padded to a common
    size, processed ``chunk`` at a time (each chunk the same shape: one
    compile), and, with several devices, sharded along the batch axis with
    ``jax.sharding`` (XLA partitions the vmapped solve; no scheduler of ours).
    """
    model = get_model(model)
    if not sets:
        return []
    cs = {s.n_channels for s in sets}
    if len(cs) != 1:
        raise BrdfError(f"batch fit: all sample sets need the same number of channels (found {sorted(cs)})")
    c = cs.pop()
    for s in sets:
        _check(s, model, loss, "auto", 1, c)
    spec = Spec(model, c, loss, 1.0)
    method = "varpro" if can_project(spec) else "lm"
    n_pad = _bucket(max(s.n for s in sets))
    devices = jax.devices()
    n_dev = len(devices) if shard else 1
    chunk = max(n_dev, (min(chunk, len(sets)) + n_dev - 1) // n_dev * n_dev)
    solve = _solver(spec, method, max_steps, True, False)
    sharding = None
    if n_dev > 1:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        sharding = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))
    results = []
    from tqdm.auto import tqdm

    bar = tqdm(total=len(sets), desc=f"fitting {model.name}", unit="set", disable=not progress)
    for start in range(0, len(sets), chunk):
        t0 = time.perf_counter()
        group = list(sets[start:start + chunk])
        real = len(group)
        group += [group[0]] * (chunk - real)
        datas = [prepare_data(s, loss, n_pad) for s in group]
        stacked = {k: np.stack([dd[k] for dd in datas]) for k in datas[0]}
        x0 = np.stack([initial_guess(spec, s, dd) for s, dd in zip(group, datas)])
        args = [jnp.asarray(x0), {k: jnp.asarray(v) for k, v in stacked.items()}]
        if sharding is not None:
            args = jax.device_put(args, sharding)
        xs, costs, steps, status = (np.asarray(a) for a in solve(*args))
        per = (time.perf_counter() - t0) / real
        for j in range(real):
            dj = {k: jnp.asarray(v) for k, v in datas[j].items()}
            results.append(_finish(spec, group[j], dj, xs[j], steps[j], status[j], method, per, 1,
                                   {"batch": True}))
        bar.update(real)
    bar.close()
    return results


def fit_channels_separately(samples: SampleSet, model, **kw) -> list[FitResult]:
    """One fit per channel, as a batch (channels as independent materials)."""
    return fit_batch([samples.select_channels(i) for i in range(samples.n_channels)], model, **kw)


__all__ = ["LOSSES", "OPTIMIZERS", "FitResult", "Spec", "compare", "fit", "fit_batch", "initial_guess",
           "prepare_data", "predict", "residuals"]
