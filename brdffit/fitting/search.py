"""The global search of a default fit: where the local solver starts, and when one start is not enough.

Measured (``benchmarks/default_fit.py``, ``docs/benchmarks.md``): one
data-driven start lands in a false minimum on sharp lobes, sparse data and
most conductors.  The search, in the order a fit runs it:

1. *Surrogate.*  A model whose colour parameters are not all affine (a
   conductor's eta and k, Ashikhmin-Shirley's rs) declares an affine model of
   the same lobe (:class:`~brdffit.models.Surrogate`: GGX or Beckmann with
   Schlick's f0; Ashikhmin-Shirley with rd (1 - rs) as one parameter).  That
   one is fitted first, by this same search, and its optimum mapped to a few
   starts of the real model (conductors: several conductors of the fitted f0,
   :func:`brdffit.fresnel.iso_f0`); the channels are independent given the
   lobe, so each channel takes the start that suits it best.
2. *Grid.*  Otherwise the 1-4 shape parameters (roughness, anisotropy,
   exponents) are scanned on a grid in the unit box (log scale where
   declared), the affine colours solved exactly at each point, on at most
   1,024 rows: the brightest quarter of the samples (a sharp lobe lives in a
   few of them) and an even stride through the rest.
3. *Starts.*  The best candidates in distinct places (at least
   :data:`MIN_DISTANCE` apart in the unit box) start the solver, two at once
   (one vmapped call).  When they disagree and the grid's favourite lost, or
   the data's sigmas say the fit does not explain them, :data:`MORE` further
   starts run: an adaptive multi-start that stops where the best cost has
   been found by several starts, without a blanket 64-start default.

Losses that are not affine in the model (``huber``, ``log``, ...) search with
``wls`` and polish under their own loss.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from ..samples import SampleSet
from .problem import LINEAR_LOSSES, Spec
from .solution import RESULTS
from .solvers import scan_fn, solve_fn
from .starts import design, diffuse_floor, from_unit, to_unit
from .varpro import can_project, split

#: points per axis of the grid over 1, 2 and 3 shape parameters; beyond, a Halton design of HALTON points
GRID = {1: 48, 2: 16, 3: 8}
HALTON = 512
#: rows the scan sees: the brightest PEAK_ROWS and an even stride through the rest
SCAN_ROWS, PEAK_ROWS = 1024, 256
#: starts solved together first, and further starts when those are not conclusive
FIRST, MORE = 2, 6
#: candidates closer than this in the unit box count as the same basin
MIN_DISTANCE = 0.12
#: a second local minimum of the scan gets a start of its own when its cost is within this factor of the best
COMPETE = 10.0
#: a chi-square this many of its standard deviations above its degrees of freedom (with sigmas: the
#: noise cannot explain it, p < 0.0014) asks for more starts
CHI2_SIGMAS = 3.0
#: relative cost difference under which two starts found the same optimum
SAME = 1e-6


@dataclasses.dataclass(frozen=True)
class Outcome:
    """The best solution of a search and how it was found."""

    x: np.ndarray
    cost: float
    steps: int
    result: int
    costs: tuple[float, ...]  #: final cost of every start solved
    found_by: int  #: how many starts reached the best cost
    escalated: bool  #: whether the first starts were not conclusive


def scan_rows(d: dict) -> dict:
    """At most SCAN_ROWS rows of the (host) data: the brightest ones and a stride through the rest.

    The shape is fixed (SCAN_ROWS) whenever the data have more rows, so that the scan compiles once.
    """
    n = d["y"].shape[0]
    if n <= SCAN_ROWS:
        return d
    bright = np.max(np.where(d["m"] > 0, d["y"], -np.inf), axis=1)
    peak = np.argpartition(-bright, PEAK_ROWS)[:PEAK_ROWS]
    rest = np.ones(n, bool)
    rest[peak] = False
    rest = np.flatnonzero(rest)
    rest = rest[np.linspace(0, len(rest) - 1, SCAN_ROWS - PEAK_ROWS).astype(int)]
    rows = np.sort(np.concatenate([peak, rest]))
    return {k: (np.asarray(v)[rows] if np.ndim(v) else v) for k, v in d.items()}


def _local_minima(costs: np.ndarray, dims: int) -> np.ndarray:
    """Whether each point of a regular grid (flattened, ``dims`` axes) is no worse than its neighbours."""
    n = GRID[dims]
    grid = costs.reshape((n,) * dims)
    padded = np.pad(grid, 1, constant_values=np.inf)
    ok = np.ones(grid.shape, bool)
    for shift in np.ndindex(*(3,) * dims):
        if all(s == 1 for s in shift):
            continue
        ok &= grid <= padded[tuple(slice(s, s + n) for s in shift)]
    return ok.ravel()


def _grid(dims: int, seed: int) -> np.ndarray:
    if dims in GRID:
        n = GRID[dims]
        axis = (np.arange(n) + 0.5) / n
        return np.stack(np.meshgrid(*([axis] * dims), indexing="ij"), -1).reshape(-1, dims)
    return np.asarray(design(HALTON, dims, seed))


def _distinct(order: np.ndarray, unit: np.ndarray, k: int) -> list[int]:
    """Up to ``k`` of ``order`` (best first), each at least MIN_DISTANCE from those taken."""
    taken: list[int] = []
    for i in order:
        if all(np.max(np.abs(unit[i] - unit[j])) >= MIN_DISTANCE for j in taken):
            taken.append(int(i))
            if len(taken) == k:
                break
    return taken


def _costs(spec: Spec, cands: np.ndarray, rows: dict) -> np.ndarray:
    """Scan costs (K, C), non-finite as inf."""
    c = np.asarray(scan_fn(spec)(jnp.asarray(cands), {k: jnp.asarray(v) for k, v in rows.items()}))
    return np.where(np.isfinite(c), c, np.inf)


def grid_candidates(spec: Spec, samples: SampleSet, d_host: dict, seed: int):
    """Candidates over the shape parameters, best first, their unit coordinates, and which are local minima."""
    layout = spec.layout
    rows = scan_rows(d_host)
    x = diffuse_floor(spec, rows, layout.default.copy())
    sp = split(spec)
    idx = np.array([i for i in sp.theta_idx] if can_project(spec) else
                   [i for i, pc in enumerate(layout.per_channel) if not pc], dtype=int)
    if idx.size == 0:
        return x[None], np.zeros((1, 0)), np.ones(1, bool)
    u = _grid(len(idx), seed)
    unit = np.tile(to_unit(layout, x), (len(u), 1))
    unit[:, idx] = u
    cands = np.repeat(x[None], len(u), axis=0)
    cands[:, idx] = from_unit(layout, unit)[:, idx]
    total = _costs(spec, cands, rows).sum(axis=1)
    minima = _local_minima(total, len(idx)) if len(idx) in GRID else np.ones(len(u), bool)
    order = np.argsort(total, kind="stable")
    minima &= total <= COMPETE * total[order[0]]
    return cands[order], unit[order][:, idx], minima[order]


def surrogate_candidates(spec: Spec, samples: SampleSet, d_host: dict, d: dict, seed: int,
                         max_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Starts mapped from the surrogate's optimum: the per-channel best first, then the rest by cost."""
    model, layout, c = spec.model, spec.layout, spec.n_channels
    sur = Spec(model.surrogate.model, c, spec.loss if spec.loss in LINEAR_LOSSES else "wls")
    best = search(sur, samples, d_host, d, seed, max_steps)
    p = sur.layout.unflatten(best.x)
    cands = []
    for q in model.surrogate.starts(p):
        full = {s.name: np.broadcast_to(np.asarray(q[s.name], float), (c,)) if s.per_channel
                else np.asarray(q[s.name], float) for s in model.params}
        cands.append(np.clip(layout.flatten(full), layout.lower, layout.upper))
    cands = np.array(cands)
    per = _costs(spec, cands, scan_rows(d_host))  # (G, C): the channels are independent given the lobe
    mixed = cands[0].copy()
    offset = 0
    for s, n in zip(model.params, layout.sizes):
        if s.per_channel:
            for ch in range(n):
                mixed[offset + ch] = cands[int(np.argmin(per[:, ch])), offset + ch]
        offset += n
    order = np.argsort(per.sum(axis=1), kind="stable")
    cands = np.concatenate([mixed[None], cands[order]])
    return cands, to_unit(layout, cands), np.ones(len(cands), bool)


def candidates(spec: Spec, samples: SampleSet, d_host: dict, d: dict, seed: int, max_steps: int):
    """Candidate starts, best first, with unit coordinates for telling basins apart and a mask of the
    candidates that are local minima of the scan (the only ones worth a start of their own)."""
    if spec.model.surrogate is not None:
        return surrogate_candidates(spec, samples, d_host, d, seed, max_steps)
    if spec.loss not in LINEAR_LOSSES and can_project(Spec(spec.model, spec.n_channels, "wls")):
        best = search(Spec(spec.model, spec.n_channels, "wls"), samples, d_host, d, seed, max_steps)
        return best.x[None], to_unit(spec.layout, best.x)[None], np.ones(1, bool)
    return grid_candidates(spec, samples, d_host, seed)


def _solve(spec: Spec, starts: np.ndarray, d: dict, max_steps: int, method: str | None = None):
    method = method or ("varpro" if can_project(spec) and not split(spec).channel_theta else "lm")
    # the search's starts are good: LM's continuation path (which makes up for a poor start) is not needed
    sol = solve_fn(spec, method, max_steps, continuation=False)(jnp.asarray(starts), d)
    cost = np.asarray(sol.cost, float)
    return np.asarray(sol.x), np.where(np.isfinite(cost), cost, np.inf), np.asarray(sol.steps), np.asarray(sol.result)


def _unexplained(spec: Spec, samples: SampleSet, cost: float) -> bool:
    """Whether the data's sigmas say the cost is too high to be noise (chi-square test, CHI2_SIGMAS)."""
    if samples.sigma is None or spec.loss not in LINEAR_LOSSES or not math.isfinite(cost):
        return False
    chi2 = 2.0 * cost
    if samples.weights is not None:  # solid-angle weights scale the residuals: undo their mean
        w = np.broadcast_to(samples.weights[:, None], samples.mask.shape)[samples.mask]
        chi2 /= max(float(np.mean(w)), 1e-300)
    dof = max(int(samples.mask.sum()) - spec.layout.size, 1)
    return chi2 > dof + CHI2_SIGMAS * math.sqrt(2.0 * dof)


def search(spec: Spec, samples: SampleSet, d_host: dict, d: dict, seed: int = 0, max_steps: int = 200,
           extra: np.ndarray | None = None, method: str | None = None) -> Outcome:
    """The default fit's solve: candidates, the first starts, more where those are not conclusive.

    ``extra`` (S, P) are further starts to solve with the first ones (a user's
    multi-start); ``method`` is the solver (``varpro`` where it applies, else ``lm``).
    """
    cands, unit, minima = candidates(spec, samples, d_host, d, seed, max_steps)
    order = np.arange(len(cands))
    first = _distinct(np.concatenate([[0], order[1:][minima[1:]]]), unit, FIRST)
    starts = cands[first]
    if extra is not None and len(extra):
        starts = np.concatenate([starts, extra])
    xs, costs, steps, results = _solve(spec, starts, d, max_steps, method)
    best = int(np.argmin(costs))
    escalated = False
    suspect = _unexplained(spec, samples, costs[best])
    disagree = len(costs) > 1 and costs[best] < costs[0] * (1.0 - SAME) - 1e-300
    if suspect or disagree or not np.isfinite(costs[best]):
        more = [i for i in _distinct(order, unit, FIRST + MORE) if i not in first]
        fill = MORE - len(more)
        pool = cands[more]
        if fill > 0:  # too few distinct candidates: space-filling starts over the whole box
            pool = np.concatenate([pool, from_unit(spec.layout, design(fill, spec.layout.size, seed + 7))])
        for k in range(0, MORE, FIRST):  # in calls of FIRST starts: the compiled solve of the first ones
            x2, c2, s2, r2 = _solve(spec, pool[k:k + FIRST], d, max_steps, method)
            xs, costs = np.concatenate([xs, x2]), np.concatenate([costs, c2])
            steps, results = np.concatenate([steps, s2]), np.concatenate([results, r2])
        best = int(np.argmin(costs))
        escalated = True
    found = int(np.sum(costs <= costs[best] * (1.0 + SAME) + 1e-300)) if np.isfinite(costs[best]) else 0
    return Outcome(xs[best], float(costs[best]), int(steps.sum()),
                   int(results[best]) if np.isfinite(costs[best]) else int(RESULTS.NONFINITE),
                   tuple(float(c) for c in costs), found, escalated)
