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

One candidate step (:func:`candidates`) and one scan cost (:func:`scan_costs`)
serve a single fit and a batch's chunk; after the first starts, one
:class:`SearchState` carries the search (its ranked candidates, the starts
solved, the decisions taken) through :func:`conclude`'s steps, the same for a
single fit, each set of a batch and the profile path.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable, NamedTuple

import numpy as np

from .. import aot
from ..errors import OptionError
from ..samples import SampleSet
from .problem import LINEAR_LOSSES, PACKED, Spec
from .solution import RESULTS
from .solvers import mapped_fn, profile_fn, profile_outputs, scan_fn, solve_fn
from .starts import design, diffuse_floor, from_unit, refine, to_unit
from .varpro import can_project, shared_basis, split

#: points per axis of the grid over 1, 2 and 3 shape parameters; beyond, a Halton design of HALTON points
GRID = {1: 48, 2: 16, 3: 8}
HALTON = 512
#: rows the scan sees: the brightest PEAK_ROWS and an even stride through the rest.  The scan is the largest part
#: of a batch's compiled work and its time follows its rows (100 cook_torrance sets of 2,500 x 3, alternating):
#: a chunk's scan takes 22-23 ms on 512 rows against 43-45 ms on 1,024, a 52-set part's 15-17 ms on 256 against
#: 25-32 ms on 512; on 256 rows the sweeps are right (default_fit.py 240/240, test_defaults full size 53/53)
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


def scan_costs(spec: Spec, cands: np.ndarray, rows: dict, live: np.ndarray | None = None) -> np.ndarray:
    """The scan's cost per channel of each candidate, non-finite as inf: (K, C) for candidates (K, P) on one
    set's rows, or (B, K, C) for a chunk's per-set candidates (B, K, P) on its stacked rows, ``live`` (B,)
    marking the sets that are not padding (the padding's costs are 0)."""
    padded = pad_candidates(spec, cands)
    c = scan_fn(spec)(padded, rows) if live is None else mapped_fn(scan_fn, spec, "scan")(live, padded, rows)
    c = np.asarray(c)[..., : cands.shape[-2], :]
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


def pad_sets(a: np.ndarray, size: int) -> np.ndarray:
    """``a`` (n, ...) padded to ``size`` rows with copies of its first: a chunk's padding sets."""
    return a if len(a) == size else np.concatenate([a, np.repeat(a[:1], size - len(a), axis=0)])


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
    solve_fn(spec, method_for(spec, method), max_steps, continuation=False).prepare(np.zeros((1 + n_extra, p)),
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
    per = scan_costs(spec, both, rows)
    mixed = rank_surrogate(spec, both, per)[0][0]  # each channel: its own solution or a better conductor
    mixed_cost = scan_costs(spec, np.concatenate([mixed[None], both[1:]]), rows)[0].sum()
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


def wls_spec(spec: Spec) -> Spec | None:
    """The ``wls`` problem a loss that is not affine searches with, where variable projection applies to it."""
    if spec.loss in LINEAR_LOSSES:
        return None
    w = Spec(spec.model, spec.n_channels, "wls")
    return w if can_project(w) else None


def candidates(spec: Spec, host: dict, seed: int, searched: Callable[[Spec], list],
               live: np.ndarray | None = None) -> list:
    """The candidate starts of each set, best first: (candidates (K, P), their unit coordinates for telling
    basins apart, a mask of those that are local minima of the scan: the only ones worth a start of their own).

    One step for a single fit and a batch: ``host`` is one set's host data (``live`` None; a list of one) or a
    chunk's, stacked along a leading axis (``live`` (B,): the sets that are not padding, a leading run; a list
    per live set).  ``searched(other)`` is each set's search of another problem, the surrogate's or ``wls``
    for a loss that is not affine (:func:`search`, or the batch's search of the chunk).  Starts mapped from a
    surrogate's optimum come per-channel best first, then the rest by cost; a grid's are ranked by their scan
    cost (:func:`rank_grids`).
    """
    stack = (lambda a: a[None]) if live is None else (lambda a: a)  # a single set as a chunk of one
    n = 1 if live is None else int(live.sum())
    if spec.model.surrogate is not None:
        starts = [surrogate_starts(spec, o.x) for o in searched(surrogate_spec(spec))]
        cands = starts[0] if live is None else pad_sets(np.stack(starts), len(live))
        per = scan_costs(spec, cands, scan_rows(host), live)
        return [rank_surrogate(spec, c, p) for c, p in zip(stack(cands)[:n], stack(per))]
    w = wls_spec(spec)
    if w is not None:
        return [(o.x[None], to_unit(spec.layout, o.x)[None], np.ones(1, bool)) for o in searched(w)]
    rows = scan_rows(host)
    cands, unit, idx = grid_base(spec, rows, seed)
    if idx.size == 0:
        return [(c, unit, np.ones(1, bool)) for c in stack(cands)[:n]]
    total = scan_costs(spec, cands, rows, live).sum(axis=-1)
    return rank_grids(stack(cands)[:n], unit, stack(total)[:n], spec, idx)


def method_for(spec: Spec, optimizer: str | None) -> str:
    """The solver ``optimizer`` means for this problem (``auto``, or None, -> ``varpro`` or ``lm``).

    ``auto`` projects where the basis is shared by all channels; with per-channel
    parameters that are not affine (a conductor's eta and k) each channel has a
    basis of its own, and LM over all parameters measured several times faster.
    """
    if optimizer is None or optimizer == "auto":
        return "varpro" if shared_basis(spec) else "lm"
    if optimizer == "varpro" and not can_project(spec):
        raise OptionError("optimizer", f"optimizer 'varpro' needs a model with affine colour parameters and loss "
                                       f"wls or cosine ('{spec.model.name}' with loss '{spec.loss}' has not)")
    return optimizer


def _solve(spec: Spec, starts: np.ndarray, d: dict, max_steps: int, method: str | None = None):
    # the search's starts are good: LM's continuation path (which makes up for a poor start) is not needed
    sol = solve_fn(spec, method_for(spec, method), max_steps, continuation=False)(starts, d)
    cost = np.asarray(sol.cost, float)
    return np.asarray(sol.x), np.where(np.isfinite(cost), cost, np.inf), np.asarray(sol.steps), np.asarray(sol.result)


#: shape dimensions whose grid (:data:`GRID`) is fine enough to be the whole search when the colours are
#: projected: the scan is then the exact profile of the cost over the shape parameter, every basin at least a
#: cell (1/48) wide holds a grid point, and its local minima are the basins worth a start.  1 only: with 2
#: (a 16 x 16 grid) ward_gmd and mitsuba_roughconductor_beckmann's surrogate miss their optimum in 2 of 240 cases
#: of ``default_fit.py``, both called converged (their excess is within the noise)
PROFILE_DIMS = (1,)


def exact_profile(spec: Spec) -> bool:
    """Whether the search's candidates are a :data:`GRID` over the shape parameters with the affine colours
    solved exactly at each point (:func:`candidates` of a projected problem of :data:`PROFILE_DIMS`)."""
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


class Start(NamedTuple):
    """One start solved: its solution, final cost (inf where not finite), steps and :class:`RESULTS` code."""

    x: np.ndarray
    cost: float
    steps: int
    result: int


@dataclasses.dataclass
class SearchState:
    """A search under way: the one object its steps read and change.

    It holds the problem (``spec``, the data on the host for the decisions and the scans, ``d`` for the
    solves), the scan's ranked candidates (``ranking``: (candidates, unit coordinates, local-minimum mask), or
    a function making them, called where first needed), the starts solved in order, and the decisions taken:
    the candidates started from, the restarts, whether the second basin won, whether the search escalated.
    """

    spec: Spec
    samples: SampleSet
    d_host: dict
    d: dict
    ranking: tuple | Callable[[], tuple]
    tried: list  #: indices into the ranking of the candidates started from
    seed: int = 0
    max_steps: int = 200
    method: str | None = None
    solved: list = dataclasses.field(default_factory=list)  #: a :class:`Start` per start, in the order solved
    restarts: int = 0  #: starts of the model's :func:`restart` solved
    second_won: bool = False  #: the scan's second basin lowered the best cost
    escalated: bool = False  #: the first starts were not conclusive
    noise: tuple[float, int] | None = dataclasses.field(init=False)  #: :func:`_noise`'s, taken once

    def __post_init__(self):
        self.noise = _noise(self.spec, self.samples)

    @functools.cached_property
    def ranked(self) -> tuple:
        return self.ranking() if callable(self.ranking) else self.ranking

    @property
    def basins(self) -> np.ndarray:
        """The ranking's best candidate and its competitive local minima: one start each at most."""
        return np.concatenate([[0], np.flatnonzero(self.ranked[2])])

    @property
    def costs(self) -> list:
        return [s.cost for s in self.solved]

    @property
    def cost(self) -> float:
        """The best cost so far (every cost is finite or inf)."""
        return float(min(self.costs))

    @property
    def best(self) -> Start:
        return self.solved[int(np.argmin(self.costs))]

    def add(self, xs, costs, steps, results) -> None:
        """Starts solved together (one compiled call), in order."""
        self.solved.extend(Start(*s) for s in zip(xs, costs, steps, results))

    def run(self, x0: np.ndarray) -> bool:
        """Solve from ``x0`` (its own compiled call: no lane waits for a slower one); whether that lowered the
        best cost."""
        before = self.cost
        self.add(*_solve(self.spec, x0[None], self.d, self.max_steps, self.method))
        return self.solved[-1].cost < before * (1.0 - SAME)

    def settled(self) -> bool:
        """Whether the best cost is finite and its start ended with a convergence test passed."""
        return math.isfinite(self.cost) and bool(RESULTS(int(self.best.result)).converged)

    def explained(self) -> bool:
        """Whether the best cost is within the data's noise (:func:`_unexplained`; always, without sigmas)."""
        return not _unexplained(self.noise, self.cost)

    def found_twice(self) -> bool:
        """Whether two starts reached the best cost, a finite one."""
        c = np.asarray(self.costs)
        return bool(np.isfinite(c.min()) and np.sum(c <= c.min() * (1.0 + SAME) + 1e-300) >= 2)

    def inconclusive(self) -> bool:
        """Whether the first starts leave the search open: the sigmas say the best does not explain the data,
        the second basin won, or the best is not finite or stalled."""
        return not self.explained() or self.second_won or not self.settled()

    def untried(self, order: np.ndarray) -> list[int]:
        """Up to :data:`MORE` candidates of ``order`` distinct from each other and from those tried."""
        return [i for i in _distinct(order, self.ranked[1], len(self.tried) + MORE) if i not in self.tried][:MORE]

    def fill(self, k: int) -> np.ndarray:
        """``k`` space-filling starts over the whole box (k, P)."""
        return from_unit(self.spec.layout, design(k, self.spec.layout.size, self.seed + 7))

    def outcome(self) -> Outcome:
        """The best start, every start's cost, and how many reached the best."""
        xs, steps, results = (np.asarray([getattr(s, f) for s in self.solved]) for f in ("x", "steps", "result"))
        costs = np.where(np.isfinite(self.costs), np.asarray(self.costs, float), np.inf)
        best = int(np.argmin(costs))
        finite = bool(np.isfinite(costs[best]))
        found = int(np.sum(costs <= costs[best] * (1.0 + SAME) + 1e-300)) if finite else 0
        return Outcome(xs[best], float(costs[best]), int(steps.sum()),
                       int(results[best]) if finite else int(RESULTS.NONFINITE), tuple(float(c) for c in costs),
                       found, self.escalated)


def _restarts(state: SearchState) -> None:
    """The model's :func:`restart` from the best solution (a conductor's other conductors of the same f0 at
    the solved lobe), while it lowers the cost, :data:`RESTARTS` rounds at most."""
    for _ in range(RESTARTS):
        x0 = restart(state.spec, state.d_host, state.best.x)
        if x0 is None:
            return
        state.restarts += 1
        if not state.run(x0):
            return


def _second_basin(state: SearchState) -> None:
    """A start from the best competitive second local minimum of the scan, where :func:`_worth_a_second`."""
    if not _worth_a_second(state.noise, state.cost):
        return
    second = [i for i in _distinct(state.basins, state.ranked[1], FIRST) if i not in state.tried]
    if second:
        state.tried.append(second[0])
        state.second_won = state.run(state.ranked[0][second[0]])


def _multi_start(state: SearchState, pool: np.ndarray, always: int) -> None:
    """Solve ``pool`` in order: its first ``always`` starts, the rest (space-filling starts) only while the
    data stay unexplained and fewer than :data:`PATIENCE` in a row failed to lower the best cost; done as soon
    as the best cost is found twice, settled, and explains the data.

    The space-filling starts are for data still unexplained (or nothing finite or settled): a model that
    cannot fit the data (real data and a model that differs) is not searched on for a false minimum that is
    not there.
    """
    stale = 0  # space-filling starts in a row that did not lower the best cost
    for j, x0 in enumerate(pool):
        if j >= always and state.settled() and (state.explained() or stale >= PATIENCE):
            return
        lowered = state.run(x0)
        stale = stale + 1 if j >= always and not lowered else 0
        if state.found_twice() and state.explained() and state.settled():
            return


def _escalate(state: SearchState) -> None:
    """Up to :data:`MORE` further distinct candidates of the scan, then space-filling starts."""
    state.escalated = True
    cands = state.ranked[0]
    if exact_profile(state.spec):
        # the scan saw every basin a cell wide: each of its other competitive local minima gets a start,
        # and space-filling starts only where nothing finite or settled came of them
        _multi_start(state, cands[state.untried(state.basins)], MORE)
        if not state.settled():
            _multi_start(state, state.fill(FILL), 0)
    else:
        # any candidate of the scan, then space-filling starts over the whole box: they serve where the
        # scan's candidates all lie in wrong basins (the sigmas still say unexplained) or too few are distinct
        more = state.untried(np.arange(len(cands)))
        _multi_start(state, np.concatenate([cands[more], state.fill(FILL + MORE - len(more))]), MORE)


def conclude(state: SearchState) -> Outcome:
    """From the first starts' solutions to the outcome: further starts where needed, one at a time.

    First the model's :func:`restart` from the solution while it lowers the cost; then the best competitive
    second local minimum of the scan where :func:`_worth_a_second`; then, where the data's sigmas say the best
    is not explained by the noise (3 standard deviations), or the second start won, or the best start stalled
    (no convergence test passed), or nothing is finite, up to :data:`MORE` distinct candidates and
    space-filling starts, ending as soon as the best cost has been reached by two starts, converged, and
    explains the data: an adaptive multi-start.
    """
    _restarts(state)
    _second_basin(state)
    if state.inconclusive():
        _escalate(state)
    return state.outcome()


def profile_path(spec: Spec, method: str | None, n_extra: int = 0) -> bool:
    """Whether a default fit runs :func:`search_profile`: an exact profile (:func:`exact_profile`) solved by
    variable projection from the scan's best point alone (no starts of the user's).  Its scan, solve and
    summary are one compiled call: the host's work between three separate calls is a third of a warm fit."""
    return exact_profile(spec) and method_for(spec, method) == "varpro" and not n_extra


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
    takes the summary at that one).  Measured on cook_torrance, 10,000 x 3 (``benchmarks/fit_speed.py``): as
    three compiled calls, the search's host work between them (the rows and their copy, the grid, the ranking)
    is a third of a warm fit; putting eleven arrays on the device and taking a dozen results back, a sixth.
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

    state = SearchState(spec, samples, d_host, d_host, ranking, [0], seed, max_steps, "varpro")
    state.add([x], [cost], [steps], [result])
    outcome = conclude(state)
    return outcome, (summ if len(outcome.costs) == 1 else None)


def search(spec: Spec, samples: SampleSet, d_host: dict, d: dict, seed: int = 0, max_steps: int = 200,
           extra: np.ndarray | None = None, method: str | None = None) -> Outcome:
    """The default fit's solve: candidates, the first starts, more where those are not conclusive.

    ``extra`` (S, P) are further starts to solve with the first ones (a user's
    multi-start); ``method`` is the solver (``varpro`` where it applies, else ``lm``).
    """
    (ranked,) = candidates(spec, d_host, seed, lambda other: [search(other, samples, d_host, d, seed, max_steps)])
    starts, first = first_starts(*ranked, extra)
    state = SearchState(spec, samples, d_host, d, ranked, first, seed, max_steps, method)
    state.add(*_solve(spec, starts, d, max_steps, method))
    return conclude(state)
