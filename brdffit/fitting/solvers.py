"""The compiled functions of a fit, built once per spec and shape and kept (in process and on disk).

``solve_fn``
    (starts (S, P), data) -> :class:`~.solution.Solution` with leading axis S:
    variable projection (``varpro``) or Levenberg-Marquardt over all
    parameters (``lm``), vmapped over starts; ``batched`` adds a leading axis
    over data sets.
``summary_fn``
    (x, data, has_sigma) -> :func:`~.uncertainty.summary`: covariance, bounds and
    identifiability in one call, so the (M, P) Jacobian never leaves the compiled code.
``scan_fn``
    (candidates (K, P), data) -> costs (K, C) per channel, for the search's candidates.
``profile_fn``
    the three in one call, for the default fit of a one-parameter profile.

Built-in models are kept on disk as exported modules (:mod:`brdffit.aot`).
"""

from __future__ import annotations

import functools
import threading

import numpy as np

import jax
import jax.numpy as jnp
from ..aot import cached
from ..models import is_builtin
from . import varpro
from .lm import levenberg_marquardt
from .problem import Spec, jacobian_groups, predict, residuals, residuals_from_prediction, unpack
from .solution import RESULTS, Solution
from .starts import refine
from .uncertainty import summary

METHODS = ("varpro", "lm")


def _varpro_solve(spec: Spec, max_steps: int):
    layout = spec.layout
    sp = varpro.split(spec)
    idx = np.array(sp.theta_idx, dtype=int)
    lo, hi = layout.lower[idx], layout.upper[idx]
    groups = jacobian_groups(spec, idx)

    def solve(x0, d) -> Solution:
        if idx.size == 0:  # nothing to iterate on: the linear solve is the whole fit
            cols, f = varpro.project(spec, jnp.zeros(0), d)
            r = residuals_from_prediction(spec, f, d).ravel()
            return Solution(varpro.assemble(spec, jnp.zeros(0), cols), 0.5 * r @ r, jnp.asarray(1),
                            jnp.asarray(RESULTS.SUCCESSFUL))
        # the colours come out of the loop beside the shape parameters (the loop's aux): no projection after it
        d = varpro.with_columns(d)  # the data's side of the normal equations: once, not at every step
        sol, cols = levenberg_marquardt(lambda t, d: varpro.residuals_and_colours(spec, t, d), x0[idx], lo, hi,
                                        (d,), max_steps=max_steps, has_aux=True, groups=groups)
        return sol._replace(x=varpro.assemble(spec, sol.x, jax.lax.stop_gradient(cols)))

    return solve


def _lm_solve(spec: Spec, max_steps: int, continuation: bool = True):
    layout = spec.layout
    lo, hi = layout.lower, layout.upper
    shape = ~layout.per_channel
    groups = jacobian_groups(spec)

    def fun(x, d):  # (N, C), not flattened (see varpro.residuals_and_colours): one channel's solve (no groups)
        # of ggx_conductor on 10,000 samples measured 6.6 ms flattened, 4.8 ms so; with groups alike
        return residuals_from_prediction(spec, predict(spec, x, d), d)

    def solve(x0, d) -> Solution:
        x0 = jnp.clip(x0, lo, hi)
        direct = levenberg_marquardt(fun, x0, lo, hi, (d,), max_steps=max_steps, groups=groups)
        if not continuation or not (shape.any() and not shape.all()):
            return direct
        # and a continuation from the same start: first move the lobe with the colours pinned (equal
        # bounds freeze them), then everything.  Each of the two paths alone was measured to end in a
        # false minimum on some data (the direct one on a conductor's eta and k, the continuation on
        # cook_torrance from its defaults); both run, the better is kept.
        pre = levenberg_marquardt(fun, x0, jnp.where(shape, lo, x0), jnp.where(shape, hi, x0), (d,),
                                  max_steps=max_steps, groups=groups)
        alt = levenberg_marquardt(fun, pre.x, lo, hi, (d,), max_steps=max_steps, groups=groups)
        take = alt.cost < direct.cost
        best = jax.tree_util.tree_map(lambda a, b: jnp.where(take, a, b), alt, direct)
        return best._replace(steps=direct.steps + pre.steps + alt.steps)

    return solve


@functools.lru_cache(maxsize=None)
def solve_fn(spec: Spec, method: str, max_steps: int, batched: bool = False, continuation: bool = True):
    """A jitted solve from several starts: (x0 (S, P), data) -> Solution (S, ...); see the module docstring.

    ``lm`` runs a direct and a continuation path from each start and keeps the
    better, unless ``continuation`` is off (starts from the search are good
    enough for the direct one alone).
    """
    def build():
        solve = _varpro_solve(spec, max_steps) if method == "varpro" else _lm_solve(spec, max_steps, continuation)
        fn = jax.vmap(solve, in_axes=(0, None))
        return jax.jit(jax.vmap(fn, in_axes=(0, 0)) if batched else fn)

    # batches may arrive sharded over devices: those are traced as usual, not exported
    return cached(f"solve/{spec.key}/{method}/{max_steps}/{continuation}", build=build,
                  enabled=is_builtin(spec.model) and not batched, poly=(0, 1))


@functools.lru_cache(maxsize=None)
def summary_fn(spec: Spec):
    """The uncertainty summary at x (:func:`~.uncertainty.summary`): one compiled call."""
    return cached(f"summary/{spec.key}", build=lambda: jax.jit(lambda x, d, has_sigma: summary(spec, x, d, has_sigma)),
                  enabled=is_builtin(spec.model), poly=(1,))


@functools.lru_cache(maxsize=None)
def scan_fn(spec: Spec):
    """Per-channel costs (K, C) of many candidate vectors at once; projected parameters solved exactly."""
    project = varpro.can_project(spec)
    sp = varpro.split(spec)
    idx = np.array(sp.theta_idx, dtype=int)

    def one(x, d):
        r = varpro.residuals(spec, x[idx], d) if project else residuals(spec, x, d)
        r = r.reshape(-1, spec.n_channels)
        return 0.5 * jnp.sum(r * r, axis=0)

    def build():
        if varpro.shared_basis(spec) and idx.size:  # the Gram form: several times faster
            return jax.jit(lambda xs, d: varpro.scan_costs(spec, xs[:, idx], d))
        return jax.jit(jax.vmap(one, in_axes=(0, None)))

    # exported for any number of rows; the candidates' count is the model's own (the scan's blocks depend on it)
    return cached(f"scan/{spec.key}/{project}", build=build, enabled=is_builtin(spec.model), poly=(1,))


#: the summary's entries as :func:`profile_fn` returns them: (name, shape in parameters P, boolean)
PROFILE_SUMMARY = (("rss", (), False), ("n_used", (), False), ("rmse", (), False), ("cov", ("p", "p"), False),
                   ("at_bound", ("p",), True), ("col_ok", ("p",), True), ("normal", ("p", "p"), False))


@functools.lru_cache(maxsize=None)
def profile_fn(spec: Spec, max_steps: int):
    """The first start of a default fit of a one-parameter profile (:func:`~.search.search_profile`) in one
    compiled call: (grid candidates (K, P), packed data (7 + 3C, N) (:func:`~.problem.unpack`), scan rows (R,),
    has_sigma) -> one vector of the scan costs (K, C), x, cost, steps, result and the summary
    (:data:`PROFILE_SUMMARY`; :func:`profile_outputs` takes it apart).

    The scan's rows are taken from the data on the device, the best grid point is moved to the vertex of its
    parabola (:func:`~.starts.refine`, the host's own code on jax.numpy), the projected solve runs from it
    (as :func:`solve_fn`'s) and the summary is taken at its solution (:func:`summary_fn`'s).  One array in
    and one out: the per-array costs of eleven data arrays in and a dozen results out were a sixth of a warm
    fit (measured below, in :func:`~.search.search_profile`).
    """
    idx = np.array(varpro.split(spec).theta_idx, dtype=int)
    solve = _varpro_solve(spec, max_steps)
    c = spec.n_channels

    def profile(cands, packed, rows, has_sigma):
        # each array its own buffer: as slices of the one array the solve's loop took 1 ms more (4.06 against
        # 2.99 ms, cook_torrance 10,000 x 3), the copies cost a few microseconds
        d = jax.lax.optimization_barrier(unpack(packed, c, jnp.ones((), packed.dtype)))
        sub = {k: (jnp.take(v, rows, axis=0) if jnp.ndim(v) else v) for k, v in d.items()}
        costs = varpro.scan_costs(spec, cands[:, idx], sub)
        costs = jnp.where(jnp.isfinite(costs), costs, jnp.inf)
        total = jnp.sum(costs, axis=1)
        best = jnp.argmin(total)  # the first of equal costs, as the host's stable sort
        points = (jnp.arange(total.shape[0]) == best)[None]
        n = round(total.shape[0] ** (1.0 / idx.size))  # a regular grid's points per axis
        start = refine(spec, cands[None], np.zeros((1, idx.size)), total[None], idx, points, n, jnp)[0, best]
        sol = solve(start, d)
        summ = summary(spec, sol.x, d, has_sigma)
        parts = [costs, sol.x, sol.cost, sol.steps, sol.result] + [summ[k] for k, _, _ in PROFILE_SUMMARY]
        return jnp.concatenate([jnp.ravel(q).astype(packed.dtype) for q in parts])

    return cached(f"profile/{spec.key}/{max_steps}", build=lambda: jax.jit(profile), enabled=is_builtin(spec.model),
                  poly=((1, -1), 2))


@functools.lru_cache(maxsize=None)
def _profile_layout(p: int, c: int, k: int) -> tuple:
    """Where :func:`profile_fn`'s vector holds each output: (name, start, stop, shape, boolean), in order."""
    shapes = [("costs", (k, c), False), ("x", (p,), False), ("cost", (), False), ("steps", (), False),
              ("result", (), False)] + [(n, tuple(p for _ in shape), b) for n, shape, b in PROFILE_SUMMARY]
    out, at = [], 0
    for name, shape, boolean in shapes:
        size = int(np.prod(shape, dtype=int))
        out.append((name, at, at + size, shape, boolean))
        at += size
    return tuple(out)


def profile_outputs(spec: Spec, k: int, out: np.ndarray):
    """:func:`profile_fn`'s vector taken apart (views): scan costs (K, C), x, cost, steps, result, summary.

    The offsets are computed once per shape: computed at every call they were 0.07 ms of a 4 ms warm fit."""
    parts = {}
    for name, start, stop, shape, boolean in _profile_layout(spec.layout.size, spec.n_channels, k):
        v = out[start:stop].reshape(shape)
        parts[name] = v != 0 if boolean else v
    summ = {name: parts[name] for name, _, _ in PROFILE_SUMMARY}
    return parts["costs"], parts["x"], float(parts["cost"]), int(parts["steps"]), int(parts["result"]), summ


_MAPPED: dict = {}
_MAPPED_LOCK = threading.Lock()


def mapped_fn(fn_of_spec, spec: Spec, name: str, *fn_args):
    """A per-set compiled function mapped over the sets of a chunk (a batch), compiled and kept on disk:
    ``(live (B,), *args) -> outputs``, each with a leading axis B.

    ``lax.map`` (a loop over the sets inside one compiled call), not ``vmap``:
    vmapped, the iterative solve runs every set's lane until the slowest set
    converges and its small matrix products become batched ones; measured on
    64 cook_torrance sets of 2,560 x 3 values, the loop took half the time per
    set of the vmap.  A set that is not ``live`` (the padding of a chunk to its
    compiled size) is skipped: its outputs are zeros.
    """
    key = (name, spec, fn_args)
    fn = _MAPPED.get(key)
    if fn is None:
        with _MAPPED_LOCK:  # a batch's parts ask from threads at once: one function, compiled once
            fn = _MAPPED.get(key)
            if fn is None:
                inner = fn_of_spec(spec, *fn_args)
                fn = _MAPPED[key] = cached(f"mapped/{name}/{spec.key}/{fn_args}",
                                           build=lambda: jax.jit(lambda live, *a: jax.lax.map(
                                               lambda z: _unless_padding(inner.fn, *z), (live,) + a)),
                                           enabled=is_builtin(spec.model))
    return fn


def _unless_padding(fn, live, *args):
    """``fn(*args)``, or zeros of its outputs' shapes where the set is not ``live`` (a real branch in the
    loop: a chunk's padding costs nothing)."""
    shapes = jax.eval_shape(fn, *args)
    return jax.lax.cond(live, lambda: fn(*args),
                        lambda: jax.tree_util.tree_map(lambda sd: jnp.zeros(sd.shape, sd.dtype), shapes))


def clear() -> None:
    """Forget every compiled function of this module (and JAX's caches): bounds the memory of a long process."""
    for fn in (solve_fn, summary_fn, scan_fn, profile_fn):
        fn.cache_clear()
    _MAPPED.clear()
    jax.clear_caches()
