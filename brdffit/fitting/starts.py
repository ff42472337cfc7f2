"""Where solves start: the unit box, a space-filling design, and the data-driven guess.

The candidates are made with numpy and scored by one compiled call
(:func:`brdffit.fitting.solvers.scan_fn`); the unit box maps also run inside
the compiled default fit of a one-parameter profile (``xp``).
"""

from __future__ import annotations

import functools
import math
from typing import Callable

import numpy as np

from ..params import Layout
from ..samples import SampleSet
from .problem import Spec
from .varpro import can_project, split


def to_unit(layout: Layout, x, xp=np):
    """Map parameters to [0, 1] (log scale for log-scale parameters); ``xp``: numpy, or jax.numpy inside a
    compiled call."""
    lo, hi, lg = layout.lower, layout.upper, layout.log_scale
    llo = np.log(np.maximum(lo, hi * 1e-8))
    return xp.where(lg, (xp.log(xp.maximum(x, np.exp(llo))) - llo) / (np.log(hi) - llo), (x - lo) / (hi - lo))


def from_unit(layout: Layout, u, xp=np):
    """The inverse of :func:`to_unit`, clipped into the box."""
    lo, hi, lg = layout.lower, layout.upper, layout.log_scale
    llo = np.log(np.maximum(lo, hi * 1e-8))
    x = xp.where(lg, xp.exp(llo + u * (np.log(hi) - llo)), lo + u * (hi - lo))
    return xp.clip(x, lo, hi)


_PRIMES = (2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47, 53, 59, 61, 67, 71, 73, 79, 83, 89, 97)


@functools.lru_cache(maxsize=64)
def design(n: int, dim: int, seed: int) -> np.ndarray:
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
    out.setflags(write=False)
    return out


def diffuse_mask(spec: Spec) -> np.ndarray:
    """Flat entries of the per-channel parameters declared with role ``diffuse``."""
    return np.concatenate([np.full(n, s.per_channel and s.role == "diffuse")
                           for s, n in zip(spec.model.params, spec.layout.sizes)])


def diffuse_floor(spec: Spec, d: dict, x: np.ndarray) -> np.ndarray:
    """``x`` with its diffuse parameters at pi times the 10th percentile of each channel of the data ``d``.

    ``d`` may be stacked along a leading set axis (``y`` of shape (B, N, C)): then (B, P), every set's own.
    """
    layout = spec.layout
    y, m = np.asarray(d["y"]), np.asarray(d["m"])
    stacked = y.ndim == 3
    if not stacked:
        y, m = y[None], m[None]
    x = np.repeat(np.asarray(x, float)[None], len(y), axis=0)
    mask = diffuse_mask(spec)
    if mask.any():
        used = m > 0
        count = used.sum(axis=1)  # (B, C)
        k = (0.1 * np.maximum(count - 1, 0)).astype(int)  # the rank int(0.1 (n - 1)) of the 10th percentile
        ranked = np.sort(np.where(used, y, np.inf), axis=1)
        floor = np.where(count > 0, math.pi * np.take_along_axis(ranked, k[:, None, :], axis=1)[:, 0], 0.5)
        x[:, mask] = np.clip(np.tile(floor, (1, mask.sum() // spec.n_channels)), layout.lower[mask],
                             layout.upper[mask])
    return x if stacked else x[0]


def subsample(d: dict, size: int = 1024) -> dict:
    """An evenly strided subsample of at most ``size`` rows (host arrays: the same shape for every data set)."""
    n = d["y"].shape[0]
    if n <= size:
        return d
    return {k: (np.asarray(v)[:: n // size][:size] if np.ndim(v) else v) for k, v in d.items()}


def initial_guess(spec: Spec, samples: SampleSet, d: dict, scan: Callable, seed: int = 0) -> np.ndarray:
    """Data-driven start: diffuse level from the darkest samples, the rest from a coarse scan.

    The diffuse parameters start at pi times the 10th percentile of each
    channel (the floor a diffuse term explains); the iterated parameters are
    chosen from 32 space-filling candidates by their cost (``scan``: candidates
    (K, P) and data -> per-channel costs (K, C)), with the projected parameters solved exactly
    where variable projection applies (else at their defaults).  This finds
    the lobe width from the peak without model-specific rules.
    """
    layout = spec.layout
    x = diffuse_floor(spec, d, layout.default)
    sp = split(spec)
    idx = np.array(sp.theta_idx if can_project(spec) else
                   [i for i, pc in enumerate(layout.per_channel) if not pc], dtype=int)
    if idx.size == 0:
        return x
    n_cand = 32
    cands = np.repeat(x[None], n_cand, axis=0)
    unit = np.tile(to_unit(layout, x), (n_cand - 1, 1))
    unit[:, idx] = design(n_cand - 1, len(idx), seed)
    cands[1:, idx] = from_unit(layout, unit)[:, idx]
    costs = np.asarray(scan(cands, subsample(d))).sum(axis=-1)
    costs = np.where(np.isfinite(costs), costs, np.inf)
    return cands[int(np.argmin(costs))]


def space_filling_starts(spec: Spec, first: np.ndarray, k: int, seed: int) -> np.ndarray:
    """``k`` starts: ``first`` then a shifted Halton design over the box (log scale where marked)."""
    if k <= 1:
        return first[None]
    u = design(k - 1, spec.layout.size, seed + 1)
    return np.concatenate([first[None], from_unit(spec.layout, u)])


def refine(spec: Spec, cands, unit, total, idx: np.ndarray, points, n: int, xp=np):
    """Move the grid ``points`` (a mask, (B, K)) to the vertex of the parabola through each one and its two
    neighbours, axis by axis (at most half a cell), on a regular grid of ``n`` points per axis: a start that
    close to the minimum saves the solver a step or two.  ``cands`` (B, K, P) and ``total`` (B, K): every set
    of a chunk at once; ``xp``: numpy, or jax.numpy inside the compiled default fit
    (:func:`~.solvers.profile_fn`)."""
    dims = unit.shape[1]
    grid = total.reshape((total.shape[0],) + (n,) * dims)
    layout = spec.layout
    u = to_unit(layout, cands, xp)
    for ax in range(dims):
        a = ax + 1
        pad = [(0, 0)] * (dims + 1)
        pad[a] = (1, 1)
        g = xp.pad(grid, pad, constant_values=np.inf)  # no neighbour beyond an edge: not refined there
        fm = xp.take(g, np.arange(0, n), axis=a)
        fp = xp.take(g, np.arange(2, n + 2), axis=a)
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            curv = fm - 2.0 * grid + fp
            ok = xp.isfinite(curv) & (curv > 0)
            step = xp.where(ok, xp.clip(0.5 * (fm - fp) / xp.where(ok, curv, 1.0), -0.5, 0.5) / n, 0.0)
        shift = xp.where(points, step.reshape(total.shape[0], -1), 0.0)
        u = u + shift[..., None] * (np.arange(u.shape[-1]) == idx[ax])
    return xp.where(points[..., None] & np.isin(np.arange(cands.shape[-1]), idx), from_unit(layout, u, xp), cands)
