"""Many fits at once: the default fit of every data set, with its device work in vmapped, compiled calls.

A batch runs the same search as :func:`~.api.fit` (:mod:`.search`), phase by
phase for a whole chunk of data sets: the scans of all sets in one compiled
call, the first starts of all sets in one, the uncertainty summaries of all
sets in one.  Only the decisions between phases (which candidates start, which
sets need more starts) are taken on the host, per set, by the very functions
the single fit uses; a set whose first starts are not conclusive takes its
further starts alone, as a single fit would.  So a batch gives the same
results as a loop of single fits (the tests hold them to 1e-6) without a
loop's per-call overhead.

Sets are grouped into buckets of equal channel count and padded size (each
bucket compiles once), and processed ``chunk`` sets at a time; with several
devices a chunk is sharded along the batch axis with ``jax.sharding`` (XLA
partitions the vmapped calls; no scheduler of ours).
"""

from __future__ import annotations

import time
from typing import Callable, Sequence

import jax
import numpy as np

from ..errors import BrdfError
from ..models import Model, get_model
from ..results import FitResult
from ..samples import SampleSet
from . import search as S
from .problem import Spec, bucket, check_enough_samples, prepare_data
from .solvers import mapped_fn as _batched
from .solvers import scan_fn, solve_fn, summary_fn
from .starts import design, from_unit, to_unit


def _stack(dicts: Sequence[dict]) -> dict:
    return {k: np.stack([d[k] for d in dicts]) for k in dicts[0]}


def _costs(spec: Spec, cands: np.ndarray, rows: dict) -> np.ndarray:
    """Scan costs (B, K, C) of per-set candidates (B, K, P) on stacked rows."""
    c = np.asarray(_batched(scan_fn, spec, "scan")(cands, rows))
    return np.where(np.isfinite(c), c, np.inf)


def batch_candidates(spec: Spec, sets, datas, stacked, rows, seed, max_steps, sharding, on_device=None):
    """Per set: (candidates, unit coordinates, local-minimum mask), as :func:`.search.candidates` gives them."""
    if spec.model.surrogate is not None:
        bests = batch_search(S.surrogate_spec(spec), sets, datas, stacked, seed, max_steps, sharding=sharding,
                             on_device=on_device)
        cands = np.stack([S.surrogate_starts(spec, b.x) for b in bests])
        per = _costs(spec, cands, rows)
        return [S.rank_surrogate(spec, c, p) for c, p in zip(cands, per)]
    w = S.wls_spec(spec)
    if w is not None:
        bests = batch_search(w, sets, datas, stacked, seed, max_steps, sharding=sharding, on_device=on_device)
        return [(b.x[None], to_unit(spec.layout, b.x)[None], np.ones(1, bool)) for b in bests]
    cands, unit, idx = S.grid_base(spec, rows, seed)
    if idx.size == 0:
        return [(c, unit, np.ones(1, bool)) for c in cands]
    total = _costs(spec, cands, rows).sum(axis=-1)
    return [S.rank_grid(c, unit, t, spec, idx) for c, t in zip(cands, total)]


def batch_search(spec: Spec, sets, datas, stacked, seed=0, max_steps=200, extra=None, method=None,
                 sharding=None, on_device=None) -> list[S.Outcome]:
    """:func:`.search.search` for every set of a chunk (``datas``: the sets' host data, ``stacked``: the same
    stacked along a leading axis, ``on_device``: ``stacked`` already on the device, so that the solves do not copy
    it again)."""
    rows = S.scan_rows(stacked)
    ranked = batch_candidates(spec, sets, datas, stacked, rows, seed, max_steps, sharding, on_device)
    firsts = [S.first_starts(c, u, m, extra) for c, u, m in ranked]
    width = max(len(st) for st, _ in firsts)
    # pad each set's starts to the widest with copies of its first start: a copy reaches the same optimum in
    # the same steps, and is left out of the outcome below
    starts = np.stack([np.concatenate([st, np.repeat(st[:1], width - len(st), axis=0)]) for st, _ in firsts])
    args = (starts, stacked if on_device is None else on_device)
    if sharding is not None:  # XLA partitions a vmapped solve over the devices
        solve = solve_fn(spec, S._method(spec, method), max_steps, batched=True, continuation=False).fn
        sol = solve(*jax.device_put(args, sharding))
    else:
        sol = _batched(solve_fn, spec, "solve", S._method(spec, method), max_steps, False, False)(*args)
    xs, cost, steps, res = (np.asarray(a) for a in (sol.x, sol.cost, sol.steps, sol.result))
    cost = np.where(np.isfinite(cost), cost, np.inf)
    out = []
    for i, ((st, first), (cands, unit, minima)) in enumerate(zip(firsts, ranked)):
        n = len(st)
        out.append(S.conclude(spec, sets[i], datas[i], datas[i], cands, unit, minima, first, xs[i, :n], cost[i, :n],
                              steps[i, :n], res[i, :n], seed, max_steps, method))
    return out


def fit_batch(sets: Sequence[SampleSet], model: str | Model, loss: str = "wls", max_steps: int = 200,
              chunk: int = 64, progress: bool = True, shard: bool = True, starts: int = 1, seed: int = 0,
              loss_scale: float | None = None, use_weights: bool = True, max_memory=None,
              on_result: Callable[[int, FitResult], None] | None = None, fixed_chunk: bool = False
              ) -> list[FitResult]:
    """Fit many sample sets with the default fit, a chunk of sets per compiled call; results in input order.

    Sets of different channel counts and sizes are grouped into buckets, each
    compiled once.  ``on_result(index, result)`` is called as each result is
    ready (a chunk at a time), for streaming writers.  ``fixed_chunk`` pads
    every call to ``chunk`` sets, also a last, partial one, so that a stream of
    groups of any size reuses one compiled shape.
    """
    from .api import _check_options, check_memory, result_of, whole

    model = get_model(model)
    if not sets:
        return []
    _check_options("auto", loss, starts, max_steps)
    whole("chunk", chunk)
    for s in sets:
        check_enough_samples(s, model)
    groups: dict = {}
    for i, s in enumerate(sets):
        groups.setdefault((s.n_channels, bucket(s.n)), []).append(i)
    devices = jax.devices()
    n_dev = len(devices) if shard else 1
    sharding = None
    if n_dev > 1:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        sharding = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))
    from tqdm.auto import tqdm

    results: list = [None] * len(sets)
    bar = tqdm(total=len(sets), desc=f"fitting {model.name}", unit="set", disable=not progress)
    for (c, n_pad), idx in groups.items():
        spec = Spec(model, c, loss)
        # equal chunks of at most ``chunk`` sets (100 sets: two of 50, not 64 and a padded 64)
        want = chunk if fixed_chunk else -(-len(idx) // -(-len(idx) // chunk))
        size = max(n_dev, (want + n_dev - 1) // n_dev * n_dev)
        check_memory(spec, n_pad, S.FIRST + starts - 1, size, max_memory)
        extra = from_unit(spec.layout, design(starts - 1, spec.layout.size, seed + 1)) if starts > 1 else None
        for begin in range(0, len(idx), size):
            t0 = time.perf_counter()
            part = idx[begin:begin + size]
            group = [sets[i] for i in part]
            group += [group[0]] * (size - len(part))  # a full chunk: the same compiled shape every time
            datas = [prepare_data(s, loss, n_pad, use_weights=use_weights, loss_scale=loss_scale) for s in group]
            stacked = _stack(datas)
            dev = jax.device_put(stacked) if sharding is None else None  # once for the solves and the summary
            outs = batch_search(spec, group, datas, stacked, seed, max_steps, extra, sharding=sharding, on_device=dev)
            has_sigma = np.array([s.sigma is not None for s in group])
            xs = np.stack([o.x for o in outs])
            summarize = _batched(summary_fn, spec, "summary")
            summ = summarize(xs, dev, has_sigma) if sharding is None else summarize.fn(
                *jax.device_put((xs, stacked, has_sigma), sharding))
            summ = {k: np.asarray(v) for k, v in summ.items()}
            per = (time.perf_counter() - t0) / len(part)
            for j, i in enumerate(part):
                o = outs[j]
                r = result_of(spec, sets[i], o.x, {k: v[j] for k, v in summ.items()}, o.steps, o.result, "varpro"
                              if S._method(spec, None) == "varpro" else "lm", per, starts,
                              o.costs if len(o.costs) > 1 else (), batch=True, outcome=o)
                results[i] = r
                if on_result is not None:
                    on_result(i, r)
            bar.update(len(part))
    bar.close()
    if any(r is None for r in results):  # pragma: no cover - every index belongs to one group
        raise BrdfError("batch fit: a set was not fitted")
    return results
