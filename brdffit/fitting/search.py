"""The global search of a default fit: where the local solver starts, and when one start is not enough.

(Over 400 lines: the scan, its candidates, the surrogates' restarts and the adaptive multi-start are one
algorithm, read best top to bottom.)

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
   256 rows: the 128 brightest samples (a sharp lobe lives in a few of them)
   and an even stride through the rest.
3. *Starts.*  The best candidate starts the solver.  The best competitive
   local minimum of the scan in another place (at least :data:`MIN_DISTANCE`
   apart in the unit box) gets a start of its own unless the data's sigmas
   say the first fit already explains them.  When the second won, or the
   sigmas say the best fit does not explain the data, up to :data:`MORE`
   further candidates of the scan run one at a time, then, while the sigmas
   still say unexplained, up to :data:`FILL` space-filling starts (ending
   after :data:`PATIENCE` in a row that found nothing lower): an
   adaptive multi-start that stops once the best cost has been found twice
   and explains the data, without a blanket 64-start default.  Where the
   scan is the exact profile of the cost over one shape parameter
   (:func:`exact_profile`), the further starts are its other local minima.

Losses that are not affine in the model (``huber``, ``log``, ...) search with
``wls`` and polish under their own loss.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from .. import aot
from ..samples import SampleSet
from .problem import LINEAR_LOSSES, PACKED, Spec
from .solution import RESULTS
from .solvers import profile_fn, profile_outputs, scan_fn, solve_fn
from .starts import design, diffuse_floor, from_unit, refine, to_unit
from .varpro import can_project, shared_basis, split

#: points per axis of the grid over 1, 2 and 3 shape parameters; beyond, a Halton design of HALTON points
GRID = {1: 48, 2: 16, 3: 8}
HALTON = 512
#: rows the scan sees: the brightest PEAK_ROWS and an even stride through the rest.  The scan is the largest part
#: of a batch's compiled work: 1,024 -> 512 rows measured the chunk's scan 43-45 -> 22-23 ms (100 cook_torrance
#: sets of 2,500 x 3), 512 -> 256 a 52-set part's 25-32 -> 15-17 ms, alternating, with the batch 90-96 -> 81-98 ms;
#: each time the sweeps stayed right (default_fit.py 240/240, test_defaults full size 53/53)
SCAN_ROWS, PEAK_ROWS = 256, 128
#: basins tried before escalating (the best and the best competitive other one), and further starts after
FIRST, MORE = 2, 6
#: space-filling starts at most after the :data:`MORE` candidates, while the data stay unexplained, and while
#: fewer than PATIENCE of them in a row have failed to lower the best cost
FILL, PATIENCE = 12, 3
#: candidates closer than this in the unit box count as the same basin
MIN_DISTANCE = 0.12
#: a second local minimum of the scan gets a start of its own when its cost is within this factor of the best
COMPETE = 10.0
#: a chi-square this many of its standard deviations above its degrees of freedom (with sigmas: the
#: noise cannot explain it, p < 0.0014) asks for more starts
CHI2_SIGMAS = 3.0
#: rounds of :func:`restart` at most (each one scan and, where it promises a lower cost, one solve)
RESTARTS = 3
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


def scan_index(d: dict) -> np.ndarray | None:
    """The rows :func:`scan_rows` takes, sorted: (SCAN_ROWS,), or (B, SCAN_ROWS) for data stacked along a
    leading axis (a batch's chunk); None where the data have no more rows than that (the scan sees them all)."""
    y, m = np.asarray(d["y"]), np.asarray(d["m"])
    batched = y.ndim == 3
    n = y.shape[-2]
    if n <= SCAN_ROWS:
        return None
    if not batched:
        y, m = y[None], m[None]
    # (B, N): the brightest channel (one where over the whole array, then a loop over the channels: numpy's max
    # over a short last axis is slow, a where per channel measured 44 us for 10,240 x 3, this 36 us)
    t = np.where(m > 0, y, -np.inf)
    bright = t[..., 0].copy()
    for c in range(1, y.shape[-1]):
        np.maximum(bright, t[..., c], out=bright)
    b = len(bright)
    peak = np.sort(np.argpartition(-bright, PEAK_ROWS, axis=1)[:, :PEAK_ROWS], axis=1)
    # the stride's r-th row among the others is r plus the number of peak rows before it: with q_k = peak_k - k
    # (the other rows before peak k), r + #(q <= r), one searchsorted over all sets (offset apart).  A mask of
    # the others and its nonzero measured 3.6-3.8 ms for 52 sets of 2,560, this 1.5-1.6 ms with the rest
    r = np.linspace(0, n - PEAK_ROWS - 1, SCAN_ROWS - PEAK_ROWS).astype(int)
    off = np.arange(b)[:, None] * (n + 1)
    before = np.searchsorted((peak - np.arange(PEAK_ROWS) + off).ravel(), (r + off).ravel(), side="right")
    rest = r + before.reshape(b, -1) - np.arange(b)[:, None] * PEAK_ROWS
    rows = np.sort(np.concatenate([peak, rest], axis=1), axis=1)
    return rows if batched else rows[0]


def scan_rows(d: dict) -> dict:
    """At most SCAN_ROWS rows of the (host) data: the brightest ones and a stride through the rest.

    The shape is fixed (SCAN_ROWS) whenever the data have more rows, so that the scan compiles once.  Data
    stacked along a leading axis (a batch's chunk: ``y`` of shape (B, N, C)) give every set its own rows, the
    same as one call per set would.
    """
    rows = scan_index(d)
    if rows is None:
        return d
    # np.take, not fancy indexing: on (N, C) arrays it measured 4x faster (0.53 against 2.26 ms for 104 sets)
    if rows.ndim == 1:
        return {k: (np.take(v, rows, axis=0) if np.ndim(v) else v) for k, v in d.items()}
    n = np.shape(d["y"])[-2]
    flat = (rows + n * np.arange(len(rows))[:, None]).ravel()  # one gather per array, over the sets' rows

    def take(v):
        v = np.asarray(v)
        return np.take(v.reshape((-1,) + v.shape[2:]), flat, axis=0).reshape(rows.shape + v.shape[2:])

    return {k: (take(v) if np.ndim(v) >= 2 else v) for k, v in d.items()}


def _row_shapes(d: dict) -> dict:
    """The shapes :func:`scan_rows` gives (what :meth:`~brdffit.aot.cached.prepare` needs), without choosing rows."""
    n = np.shape(d["y"])[0]
    if n <= SCAN_ROWS:
        return d
    # zero-stride arrays stand for the shapes (no memory: the executables are keyed on shape and dtype alone)
    return {k: (np.broadcast_to(np.zeros((), np.asarray(v).dtype), (SCAN_ROWS,) + np.shape(v)[1:]) if np.ndim(v)
                else v) for k, v in d.items()}


def _local_minima(costs: np.ndarray, dims: int) -> np.ndarray:
    """Whether each point of a regular grid (flattened, ``dims`` axes; a leading set axis) is no worse than its
    neighbours."""
    n = GRID[dims]
    grid = costs.reshape((len(costs),) + (n,) * dims)
    padded = np.pad(grid, [(0, 0)] + [(1, 1)] * dims, constant_values=np.inf)
    ok = np.ones(grid.shape, bool)
    for shift in np.ndindex(*(3,) * dims):
        if all(s == 1 for s in shift):
            continue
        ok &= grid <= padded[(slice(None),) + tuple(slice(s, s + n) for s in shift)]
    return ok.reshape(len(costs), -1)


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
        if all(np.max(np.abs(unit[i] - unit[j]), initial=0.0) >= MIN_DISTANCE for j in taken):
            taken.append(int(i))
            if len(taken) == k:
                break
    return taken


def _costs(spec: Spec, cands: np.ndarray, rows: dict) -> np.ndarray:
    """Scan costs (K, C), non-finite as inf."""
    c = np.asarray(scan_fn(spec)(pad_candidates(spec, cands), rows))[: cands.shape[-2]]
    return np.where(np.isfinite(c), c, np.inf)


@functools.lru_cache(maxsize=None)
def scan_width(spec: Spec) -> int:
    """The candidate count every scan of a model with a surrogate is padded to (0: none): its starts from the
    surrogate (8 for a conductor) and its restart (9) then share one executable, one compile (1.2-1.3 s of a
    first run, measured on ggx_conductor) fewer."""
    sur = spec.model.surrogate
    if sur is None:
        return 0
    layout = surrogate_spec(spec).layout
    n = len(sur.starts(layout.unflatten(layout.default)))
    if sur.restarts is not None:
        n = max(n, len(sur.restarts(spec.layout.unflatten(spec.layout.default))) + 1)
    return n


def pad_candidates(spec: Spec, cands: np.ndarray) -> np.ndarray:
    """Candidates (..., K, P) padded to :func:`scan_width` with copies of the last (their costs are cut off)."""
    k, w = cands.shape[-2], scan_width(spec)
    if k >= w:
        return cands
    return np.concatenate([cands, np.repeat(cands[..., -1:, :], w - k, axis=-2)], axis=-2)


def _grid_size(spec: Spec) -> int:
    layout = spec.layout
    n = len(split(spec).theta_idx) if can_project(spec) else int(np.sum(~layout.per_channel))
    return 1 if n == 0 else (GRID[n] ** n if n in GRID else HALTON)


def prepare(spec: Spec, d_host: dict, n_extra: int = 0, method: str | None = None, max_steps: int = 200,
            profile: bool | None = None) -> None:
    """Start compiling (or loading) every executable the search of ``spec`` will call, in the background.

    A first fit then compiles its three to five functions two at a time instead of one after another.
    """
    if profile_path(spec, method, n_extra) if profile is None else profile:
        # one compiled call (search_profile); the single start's solve, for a search that goes on, is exported
        # at install but not compiled before a fit needs it
        n = np.shape(d_host["y"])[0]
        profile_fn(spec, max_steps).prepare_once(n, lambda: (
            _profile_cands(spec, 0), np.broadcast_to(np.zeros(()), (len(PACKED) + 3 * spec.n_channels, n)),
            np.zeros(min(n, SCAN_ROWS), int), np.asarray(False)))  # the shapes alone
        if not aot.exporting():
            return
    p = spec.layout.size
    rows = _row_shapes(d_host)
    if spec.model.surrogate is not None:
        prepare(surrogate_spec(spec), d_host, max_steps=max_steps)
        n_cand = scan_width(spec)  # the starts mapped from the surrogate, and restart()'s scan, padded alike
    elif spec.loss not in LINEAR_LOSSES and can_project(Spec(spec.model, spec.n_channels, "wls")):
        prepare(Spec(spec.model, spec.n_channels, "wls"), d_host, max_steps=max_steps)
        n_cand = 0
    else:
        n_cand = _grid_size(spec)
    # one start is the common case (the scan shows one basin): a second start compiles when first needed.  The
    # solve, the longest compile, is queued before the scan: a surrogate's search then waits for its own two,
    # and the model's solve compiles while the surrogate's scan does (measured: beckmann_conductor's first run
    # 4.33-4.62 s against 4.62-4.84 s, alternating; cook_torrance and ward 0.1 s shorter)
    solve_fn(spec, _method(spec, method), max_steps, continuation=False).prepare(np.zeros((1 + n_extra, p)),
                                                                                d_host)
    if n_cand:
        scan_fn(spec).prepare(np.zeros((n_cand, p)), rows)


@functools.lru_cache(maxsize=None)
def _grid_points(spec: Spec, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The grid over the shape parameters: their values (K, D) at the flat indices ``idx`` (D,), and their
    unit coordinates (K, D); the same for every data set (read-only, computed once)."""
    layout = spec.layout
    idx = np.array([i for i in split(spec).theta_idx] if can_project(spec) else
                   [i for i, pc in enumerate(layout.per_channel) if not pc], dtype=int)
    if idx.size == 0:
        return np.zeros((1, 0)), np.zeros((1, 0)), idx
    u = _grid(len(idx), seed)
    unit = np.zeros((len(u), layout.size))
    unit[:, idx] = u
    values = from_unit(layout, unit)[:, idx]  # elementwise: the other entries do not matter
    for a in (values, u, idx):
        a.flags.writeable = False
    return values, u, idx


def grid_base(spec: Spec, rows: dict, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The grid's candidates (before the scan) and their unit coordinates over the shape parameters.

    With ``rows`` stacked (a batch's chunk) the candidates are (B, K, P): the grid is the same for every
    set, only the diffuse floor of the other entries is each set's own.
    """
    layout = spec.layout
    stacked = np.ndim(rows["y"]) == 3
    x = diffuse_floor(spec, rows, layout.default)
    x = x if stacked else x[None]  # (B, P)
    values, unit, idx = _grid_points(spec, seed)
    if idx.size == 0:
        return (x[:, None] if stacked else x[:1]), unit, idx
    cands = np.repeat(x[:, None], len(unit), axis=1)
    cands[:, :, idx] = values
    return (cands if stacked else cands[0]), unit, idx


def rank_grids(cands: np.ndarray, unit: np.ndarray, totals: np.ndarray, spec: Spec | None = None,
               idx: np.ndarray | None = None) -> list:
    """:func:`rank_grid` of every set of a chunk at once: ``cands`` (B, K, P), ``totals`` (B, K); a list of
    (candidates, unit coordinates, minima) per set."""
    dims = unit.shape[1]
    minima = _local_minima(totals, dims) if dims in GRID else np.ones(totals.shape, bool)
    order = np.argsort(totals, axis=1, kind="stable")
    minima &= totals <= COMPETE * np.take_along_axis(totals, order[:, :1], axis=1)
    if spec is not None and dims in GRID:
        best = np.zeros(totals.shape, bool)
        np.put_along_axis(best, order[:, :1], True, axis=1)
        cands = refine(spec, cands, unit, totals, idx, minima | best, GRID[dims])
    return [(c[o], unit[o], m[o]) for c, o, m in zip(cands, order, minima)]


def rank_grid(cands: np.ndarray, unit: np.ndarray, total: np.ndarray, spec: Spec | None = None,
              idx: np.ndarray | None = None):
    """Grid candidates best first by their scan cost, with the mask of competitive local minima (refined to
    their parabola's vertex when ``spec`` and the shape indices ``idx`` are given)."""
    return rank_grids(cands[None], unit, total[None], spec, idx)[0]


def grid_candidates(spec: Spec, samples: SampleSet, d_host: dict, seed: int):
    """Candidates over the shape parameters, best first, their unit coordinates, and which are local minima."""
    rows = scan_rows(d_host)
    cands, unit, idx = grid_base(spec, rows, seed)
    if idx.size == 0:
        return cands, unit, np.ones(1, bool)
    return rank_grid(cands, unit, _costs(spec, cands, rows).sum(axis=1), spec, idx)


def surrogate_spec(spec: Spec) -> Spec:
    return Spec(spec.model.surrogate.model, spec.n_channels, spec.loss if spec.loss in LINEAR_LOSSES else "wls")


def _flat_starts(spec: Spec, dicts) -> np.ndarray:
    """Parameter dicts of ``spec``'s model as clipped flat starts (G, P)."""
    layout, c = spec.layout, spec.n_channels
    cands = []
    for q in dicts:
        full = {s.name: np.broadcast_to(np.asarray(q[s.name], float), (c,)) if s.per_channel
                else np.asarray(q[s.name], float) for s in spec.model.params}
        cands.append(np.clip(layout.flatten(full), layout.lower, layout.upper))
    return np.array(cands)


def surrogate_starts(spec: Spec, x_surrogate: np.ndarray) -> np.ndarray:
    """Starts of ``spec``'s model mapped from its surrogate's optimum (G, P)."""
    return _flat_starts(spec, spec.model.surrogate.starts(surrogate_spec(spec).layout.unflatten(x_surrogate)))


def restart(spec: Spec, d_host: dict, x: np.ndarray) -> np.ndarray | None:
    """A start of the surrogate's ``restarts`` map from the solution ``x`` whose scan cost is below x's own
    (each channel taking its best: the channels are independent given the lobe), or None."""
    again = spec.model.surrogate.restarts if spec.model.surrogate is not None else None
    if again is None:
        return None
    both = np.concatenate([x[None], _flat_starts(spec, again(spec.layout.unflatten(x)))])
    rows = scan_rows(d_host)
    per = _costs(spec, both, rows)
    mixed = rank_surrogate(spec, both, per)[0][0]  # each channel: its own solution or a better conductor
    mixed_cost = _costs(spec, np.concatenate([mixed[None], both[1:]]), rows)[0].sum()
    return mixed if mixed_cost < per[0].sum() * (1.0 - SAME) else None


def rank_surrogate(spec: Spec, cands: np.ndarray, per: np.ndarray):
    """The per-channel best start first (the channels are independent given the lobe), then all by cost."""
    layout = spec.layout
    mixed = cands[0].copy()
    offset = 0
    for s, n in zip(spec.model.params, layout.sizes):
        if s.per_channel:
            for ch in range(n):
                mixed[offset + ch] = cands[int(np.argmin(per[:, ch])), offset + ch]
        offset += n
    order = np.argsort(per.sum(axis=1), kind="stable")
    cands = np.concatenate([mixed[None], cands[order]])
    return cands, to_unit(layout, cands), np.ones(len(cands), bool)


def surrogate_candidates(spec: Spec, samples: SampleSet, d_host: dict, d: dict, seed: int, max_steps: int):
    """Starts mapped from the surrogate's optimum: the per-channel best first, then the rest by cost."""
    best = search(surrogate_spec(spec), samples, d_host, d, seed, max_steps)
    cands = surrogate_starts(spec, best.x)
    return rank_surrogate(spec, cands, _costs(spec, cands, scan_rows(d_host)))


def wls_spec(spec: Spec) -> Spec | None:
    """The ``wls`` problem a loss that is not affine searches with, where variable projection applies to it."""
    if spec.loss in LINEAR_LOSSES:
        return None
    w = Spec(spec.model, spec.n_channels, "wls")
    return w if can_project(w) else None


def candidates(spec: Spec, samples: SampleSet, d_host: dict, d: dict, seed: int, max_steps: int):
    """Candidate starts, best first, with unit coordinates for telling basins apart and a mask of the
    candidates that are local minima of the scan (the only ones worth a start of their own)."""
    if spec.model.surrogate is not None:
        return surrogate_candidates(spec, samples, d_host, d, seed, max_steps)
    if wls_spec(spec) is not None:
        best = search(wls_spec(spec), samples, d_host, d, seed, max_steps)
        return best.x[None], to_unit(spec.layout, best.x)[None], np.ones(1, bool)
    return grid_candidates(spec, samples, d_host, seed)


def _method(spec: Spec, method: str | None) -> str:
    return method or ("varpro" if shared_basis(spec) else "lm")


def _solve(spec: Spec, starts: np.ndarray, d: dict, max_steps: int, method: str | None = None):
    # the search's starts are good: LM's continuation path (which makes up for a poor start) is not needed
    sol = solve_fn(spec, _method(spec, method), max_steps, continuation=False)(starts, d)
    cost = np.asarray(sol.cost, float)
    return np.asarray(sol.x), np.where(np.isfinite(cost), cost, np.inf), np.asarray(sol.steps), np.asarray(sol.result)


#: shape dimensions whose grid (:data:`GRID`) is fine enough to be the whole search when the colours are
#: projected: the scan is then the exact profile of the cost over the shape parameter, every basin at least a
#: cell (1/48) wide holds a grid point, and its local minima are the basins worth a start.  Measured
#: (``default_fit.py``): with 2 (a 16 x 16 grid) ward_gmd and mitsuba_roughconductor_beckmann's surrogate missed
#: their optimum in 2 of 240 cases, both called converged (their excess was within the noise): 1 only
PROFILE_DIMS = (1,)


def exact_profile(spec: Spec) -> bool:
    """Whether the search's candidates are a :data:`GRID` over the shape parameters with the affine colours
    solved exactly at each point (:func:`grid_candidates` on a projected problem of :data:`PROFILE_DIMS`)."""
    return (spec.model.surrogate is None and wls_spec(spec) is None and can_project(spec)
            and len(split(spec).theta_idx) in PROFILE_DIMS)


def _testable(spec: Spec, samples: SampleSet) -> bool:
    """Whether the cost can be tested against the noise: the data carry sigmas and the loss is theirs."""
    return samples.sigma is not None and spec.loss in LINEAR_LOSSES


def _noise(spec: Spec, samples: SampleSet) -> tuple[float, int] | None:
    """The chi-square per unit of cost and its degrees of freedom, where the data's sigmas can test the cost
    (:func:`_testable`), else None: the data's part of :func:`_unexplained`, taken once per search."""
    if not _testable(spec, samples):
        return None
    per_cost = 2.0
    if samples.weights is not None:  # solid-angle weights scale the residuals: undo their mean
        w = np.broadcast_to(samples.weights[:, None], samples.mask.shape)[samples.mask]
        per_cost /= max(float(np.mean(w)), 1e-300)
    return per_cost, max(int(samples.mask.sum()) - spec.layout.size, 1)


def _unexplained(noise: tuple[float, int] | None, cost: float, sigmas: float = CHI2_SIGMAS) -> bool:
    """Whether the data's sigmas say the cost is too high to be noise: the chi-square more than ``sigmas`` of
    its standard deviations above its degrees of freedom (``noise``: :func:`_noise`'s; None: no test)."""
    if noise is None or not math.isfinite(cost):
        return False
    per_cost, dof = noise
    return per_cost * cost > dof + sigmas * math.sqrt(2.0 * dof)


def first_starts(cands: np.ndarray, unit: np.ndarray, minima: np.ndarray, extra=None) -> tuple[np.ndarray, list]:
    """The start solved first: the best candidate, with the user's extra starts.  Returns (starts, [0])."""
    starts = cands[:1]
    if extra is not None and len(extra):
        starts = np.concatenate([starts, extra])
    return starts, [0]


def _worth_a_second(noise: tuple[float, int] | None, cost: float) -> bool:
    """Whether the scan's second basin deserves a start: always without sigmas (nothing else can tell a
    false minimum), with sigmas when the chi-square is more than one standard deviation above its degrees
    of freedom (16% of right fits; a false minimum's excess is far larger)."""
    return noise is None or _unexplained(noise, cost, sigmas=1.0)


def conclude(spec: Spec, samples: SampleSet, d_host: dict, d: dict, cands, unit, minima, first, xs, costs, steps, results,
             seed: int, max_steps: int, method: str | None) -> Outcome:
    """From the first start's solution to the outcome: a second basin and further starts where needed.

    One start at a time (each its own compiled call: no lane waits for a slower one): first the model's
    :func:`restart` from the solution while it lowers the cost; then the best competitive
    second local minimum of the scan where :func:`_worth_a_second`; then, where the data's sigmas say the best
    is not explained by the noise (3 standard deviations), or the second start won, or the best start stalled
    (no convergence test passed), or nothing is finite, up
    to :data:`MORE` distinct candidates and space-filling starts, stopping as soon as the best cost has been
    reached by two starts, converged, and explains the data: an adaptive multi-start.  ``cands`` may be a
    function returning (cands, unit, minima) (:func:`search_profile`: the scan's ranking, made on the host only
    where a second start is considered).
    """
    xs, costs, steps, results = list(xs), list(costs), list(steps), list(results)
    ranked: list = []
    noise = _noise(spec, samples)

    def ranking():  # cands may be a function giving (cands, unit, minima): called only where they are needed
        if not ranked:
            ranked.append(cands() if callable(cands) else (cands, unit, minima))
        return ranked[0]

    def run(x0):
        x2, c2, s2, r2 = _solve(spec, x0[None], d, max_steps, method)
        xs.append(x2[0])
        costs.append(c2[0])
        steps.append(s2[0])
        results.append(r2[0])

    def settled() -> bool:  # the best start ended with a convergence test passed
        return bool(RESULTS(int(results[int(np.argmin(costs))])).converged)

    for _ in range(RESTARTS):  # a conductor's other conductors of the same f0 at the solved lobe
        x0 = restart(spec, d_host, xs[int(np.argmin(costs))])
        if x0 is None:
            break
        before = min(costs)
        run(x0)
        if not costs[-1] < before * (1.0 - SAME):
            break
    tried = list(first)
    second_won = False
    if _worth_a_second(noise, min(costs)):
        cands, unit, minima = ranking()
        second = [i for i in _distinct(np.concatenate([[0], np.flatnonzero(minima)]), unit, FIRST) if i not in tried]
        if second:
            before = min(costs)
            run(cands[second[0]])
            tried.append(second[0])
            second_won = costs[-1] < before * (1.0 - SAME)

    def escalate(pool, n_more: int) -> None:
        """Solve ``pool`` in order: its first ``n_more`` always, the rest (space-filling starts) only while the
        data stay unexplained and fewer than PATIENCE in a row failed to lower the best cost."""
        stale = 0  # space-filling starts in a row that did not lower the best cost
        for j, x0 in enumerate(pool):  # every cost is finite or inf (_solve): min() is the best
            b = min(costs)
            if j >= n_more and np.isfinite(b) and settled() and \
                    (not _unexplained(noise, b) or stale >= PATIENCE):
                # the space-filling starts are for data still unexplained (or nothing finite or settled), and
                # stop after PATIENCE in a row found nothing lower: a model that cannot fit the data (real data
                # and a model that differs) is not searched on for a false minimum that is not there
                return
            run(x0)
            stale = stale + 1 if j >= n_more and not costs[-1] < b * (1.0 - SAME) else 0
            c = np.asarray(costs)
            b = float(c.min())
            if np.isfinite(b) and np.sum(c <= b * (1.0 + SAME) + 1e-300) >= 2 and \
                    not _unexplained(noise, b) and settled():
                return  # the best cost found twice, and the data explained: enough

    best = float(min(costs))
    escalated = False
    if _unexplained(noise, best) or second_won or not np.isfinite(best) or not settled():
        escalated = True
        cands, unit, minima = ranking()
        if exact_profile(spec):
            # the scan saw every basin a cell wide: each of its other competitive local minima gets a start,
            # and space-filling starts only where nothing finite or settled came of them
            at = np.concatenate([[0], np.flatnonzero(minima)])
            escalate(cands[[i for i in _distinct(at, unit, len(tried) + MORE) if i not in tried][:MORE]], MORE)
            if not (np.isfinite(min(costs)) and settled()):
                escalate(from_unit(spec.layout, design(FILL, spec.layout.size, seed + 7)), 0)
        else:
            more = [i for i in _distinct(np.arange(len(cands)), unit, len(tried) + MORE) if i not in tried][:MORE]
            # then space-filling starts over the whole box: used where the scan's candidates all lie in wrong
            # basins (the sigmas still say unexplained) or too few are distinct
            fill = from_unit(spec.layout, design(FILL + MORE - len(more), spec.layout.size, seed + 7))
            escalate(np.concatenate([cands[more], fill]), MORE)
    xs, costs = np.asarray(xs), np.where(np.isfinite(costs), np.asarray(costs, float), np.inf)
    steps, results = np.asarray(steps), np.asarray(results)
    best = int(np.argmin(costs))
    found = int(np.sum(costs <= costs[best] * (1.0 + SAME) + 1e-300)) if np.isfinite(costs[best]) else 0
    return Outcome(xs[best], float(costs[best]), int(steps.sum()),
                   int(results[best]) if np.isfinite(costs[best]) else int(RESULTS.NONFINITE),
                   tuple(float(c) for c in costs), found, escalated)


def profile_path(spec: Spec, method: str | None, n_extra: int = 0) -> bool:
    """Whether a default fit runs :func:`search_profile`: an exact profile (:func:`exact_profile`) solved by
    variable projection from the scan's best point alone (no starts of the user's).  Its scan, solve and
    summary are one compiled call: the host's work between three calls was a third of a warm fit."""
    return exact_profile(spec) and _method(spec, method) == "varpro" and not n_extra


@functools.lru_cache(maxsize=None)
def _profile_cands(spec: Spec, seed: int) -> np.ndarray:
    """The grid's candidates (K, P) of :func:`search_profile`: its shape values, the rest at the defaults
    (the projected colours are solved, not read)."""
    values, unit, idx = _grid_points(spec, seed)
    cands = np.repeat(spec.layout.default[None], len(unit), axis=0)
    cands[:, idx] = values
    cands.flags.writeable = False
    return cands


def search_profile(spec: Spec, samples: SampleSet, d_host: dict, packed: np.ndarray, has_sigma, seed: int = 0,
                   max_steps: int = 200) -> tuple[Outcome, dict | None]:
    """:func:`search` of a :func:`profile_path` problem, its first start from one compiled call
    (:func:`~.solvers.profile_fn`: the scan on the device's own rows, the best grid point moved to its
    parabola's vertex, the solve from it and the summary at its solution), then :func:`conclude` as usual
    (a further start, rare, takes the host's arrays ``d_host``; ``packed``: :func:`~.problem.prepare_data`'s).

    Returns the outcome and the summary at its solution, or None where a further start won (the caller then
    takes the summary at that one).  Measured on cook_torrance, 10,000 x 3 (``benchmarks/fit_speed.py``): the
    search's host work between its three compiled calls (the rows and their copy, the grid, the ranking) was
    a third of a warm fit; putting eleven arrays on the device and taking a dozen results back, a sixth.
    """
    rows = scan_index(d_host)
    if rows is None:
        rows = np.arange(np.shape(d_host["y"])[0])
    cands = _profile_cands(spec, seed)
    # the packed array as it is, not put on the device first: the compiled call takes a host array (aligned,
    # uncopied) for 0.02 ms, jax.device_put measured 0.2 ms of a 4.8-5.1 ms warm fit (cook_torrance, 10,000 x 3)
    out = np.asarray(profile_fn(spec, max_steps)(cands, packed, rows, has_sigma))
    costs, x, cost, steps, result, summ = profile_outputs(spec, len(cands), out)
    cost = cost if math.isfinite(cost) else math.inf

    def ranking():
        cands, unit, idx = grid_base(spec, scan_rows(d_host), seed)
        return rank_grid(cands, unit, costs.sum(axis=1), spec, idx)

    outcome = conclude(spec, samples, d_host, d_host, ranking, None, None, [0], [x], [cost], [steps], [result],
                       seed, max_steps, "varpro")
    return outcome, (summ if len(outcome.costs) == 1 else None)


def search(spec: Spec, samples: SampleSet, d_host: dict, d: dict, seed: int = 0, max_steps: int = 200,
           extra: np.ndarray | None = None, method: str | None = None) -> Outcome:
    """The default fit's solve: candidates, the first starts, more where those are not conclusive.

    ``extra`` (S, P) are further starts to solve with the first ones (a user's
    multi-start); ``method`` is the solver (``varpro`` where it applies, else ``lm``).
    """
    cands, unit, minima = candidates(spec, samples, d_host, d, seed, max_steps)
    starts, first = first_starts(cands, unit, minima, extra)
    xs, costs, steps, results = _solve(spec, starts, d, max_steps, method)
    return conclude(spec, samples, d_host, d, cands, unit, minima, first, xs, costs, steps, results, seed, max_steps,
                    method)
