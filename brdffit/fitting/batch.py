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
bucket compiles once), and processed ``chunk`` sets at a time; on one device a
chunk is cut into equal parts, one per core, each fitted from data to results
in a thread of its own (:func:`_fit_parts`); with several devices a chunk is
sharded along the batch axis with ``jax.sharding`` (XLA partitions the vmapped
calls; no scheduler of ours).
"""

from __future__ import annotations

import os
import time
from typing import Callable, Sequence

import numpy as np

import jax
from ..errors import BrdfError
from ..models import Model, get_model
from ..results import FitResult
from ..samples import SampleSet
from . import search as S
from .problem import Spec, bucket, check_enough_samples, one_set, prepare_stack
from .solvers import mapped_fn as _batched
from .solvers import solve_fn, summary_fn
from .starts import design, from_unit
from .uncertainty import eigen, stderr_and_corr


def threads() -> int:
    """Threads a chunk's parts are fitted in, side by side: the CPUs this process may use (``BRDFFIT_THREADS``)."""
    env = os.environ.get("BRDFFIT_THREADS")
    if env:
        return max(1, int(env))
    try:
        return max(1, min(len(os.sched_getaffinity(0)), 16))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, min(os.cpu_count() or 1, 16))


_POOL: dict = {}


def _ways(n: int) -> int:
    """Parts of a chunk of ``n`` sets fitted side by side (:func:`_fit_parts`): :func:`threads`, or two halves
    where that does not divide ``n``, or one when ``n`` is odd.

    Measured on 64 cook_torrance sets of 2,560 x 3 values on a 2-core machine: the solve of all 64 in one call
    takes 104 ms, two calls of 32 in two threads 55 ms.  XLA spreads only the large elementwise loops of one call
    over the cores; the many small steps of an iterative solve run on one, so independent sets are run side by
    side.
    """
    k = threads()
    if n % k:
        k = 2 if k > 1 and n % 2 == 0 else 1
    return k


def batch_search(spec: Spec, sets, datas, stacked, seed=0, max_steps=200, extra=None, method=None,
                 sharding=None, on_device=None, live=None) -> list[S.Outcome]:
    """:func:`.search.search` for every set of a chunk (``datas``: the sets' host data, ``stacked``: the same
    stacked along a leading axis, ``on_device``: ``stacked`` already on the device, so that
    the solves do not copy it again); ``live`` (B,): the sets that are not padding, a leading run (default
    all).  Returns the live sets' outcomes."""
    live = np.ones(len(sets), bool) if live is None else live

    def searched(other: Spec) -> list[S.Outcome]:  # the surrogate's or wls problem's search, the whole chunk's
        return batch_search(other, sets, datas, stacked, seed, max_steps, sharding=sharding, on_device=on_device,
                            live=live)

    ranked = S.candidates(spec, stacked, seed, searched, live)
    firsts = [S.first_starts(c, u, m, extra) for c, u, m in ranked]
    width = max(len(st) for st, _ in firsts)
    # each set's starts padded to the widest with copies of its first start: a copy reaches the same optimum
    # in the same steps, and is left out of the outcome below
    starts = S.pad_sets(np.stack([S.pad_sets(st, width) for st, _ in firsts]), len(live))
    args = (starts, stacked if on_device is None else on_device)
    method = S.method_for(spec, method)
    if sharding is not None:  # XLA partitions a vmapped solve over the devices
        sol = solve_fn(spec, method, max_steps, batched=True, continuation=False).fn(*jax.device_put(args, sharding))
    else:
        sol = _batched(solve_fn, spec, "solve", method, max_steps, False, False)(live, *args)
    xs, cost, steps, res = (np.asarray(a) for a in (sol.x, sol.cost, sol.steps, sol.result))
    cost = np.where(np.isfinite(cost), cost, np.inf)
    out = []
    for i, ((st, first), ranking) in enumerate(zip(firsts, ranked)):
        n = len(st)  # the set's own starts, not the padding's copies
        state = S.SearchState(spec, sets[i], datas[i], datas[i], ranking, first, seed, max_steps, method)
        state.add(xs[i, :n], cost[i, :n], steps[i, :n], res[i, :n])
        out.append(S.conclude(state))
    return out


def _fit_parts(prepare, fit_part, group: list, size: int, k: int) -> list:
    """``fit_part`` of ``k`` parts of ``group`` (``size`` sets, the padding included), each in a thread of its
    own from data to results; the parts share the live sets evenly and are padded to ``size // k``.

    Split phase by phase instead (each compiled call on equal slices in threads), the threads would wait for
    each other after every compiled call, and a core would stand idle while the host takes its decisions
    between phases and formats the results.  A part of the sets per thread, from start to end, lets one
    thread's host work run while the other's compiled calls do (XLA's calls release the GIL); each part's data
    are prepared here, the second while the first part runs.  The compiled calls are the same (one part's sets
    each), so are the results.  Measured on 100 cook_torrance sets of 2,500 x 3, alternating, median of 9
    batches in three rounds: 103, 113, 128 ms this way against 115, 134, 139 ms phase by phase.

    The padding (copies of a part's first set, skipped by the compiled calls) is shared out too: 100 sets run
    as two parts of 50 and 2 copies each, not 52 and 48 + 4, so that neither part waits for the other.
    """
    m, q = size // k, -(-len(group) // k)
    parts = [group[i * q:(i + 1) * q] for i in range(k)]
    parts = [(p + [p[0]] * (m - len(p)), len(p)) for p in parts if p]
    if len(parts) == 1:
        return fit_part(parts[0][0], prepare(parts[0][0]), parts[0][1])
    pool = _POOL.get(k)
    if pool is None:
        from concurrent.futures import ThreadPoolExecutor

        pool = _POOL[k] = ThreadPoolExecutor(max_workers=k, thread_name_prefix="brdffit-part")
    futures = []
    for part, n in parts:  # each part's data prepared here, while the parts before it run
        futures.append(pool.submit(fit_part, part, prepare(part), n))
    return [r for f in futures for r in f.result()]


#: chunk sizes above this are rounded up to a multiple of it: few compiled shapes, little padding
GRAIN = 8


def _chunk_size(n_sets: int, chunk: int, fixed: bool) -> int:
    """Sets per compiled call: equal chunks of at most ``chunk`` (with chunk 64, 100 sets run as 2 x 56 in 0.32 s,
    where a padded last chunk of 64 would compute 128 in 0.39 s), rounded up to a multiple of GRAIN so that any
    number of sets compiles one of a few shapes; ``fixed`` (a stream): always ``chunk``."""
    if fixed:
        return chunk
    per = -(-n_sets // -(-n_sets // chunk))
    return per if per <= GRAIN else min(chunk, -(-per // GRAIN) * GRAIN)


def _fitting_size(spec: Spec, n_pad: int, starts: int, size: int, n_dev: int, max_memory=None) -> int:
    """``size`` sets per chunk, or fewer where that many would not fit in memory (a multiple of ``n_dev``, even
    where it is split over threads; at least ``n_dev``: :func:`~.api.check_memory` then refuses what still does
    not fit).  A database of large sets (MERL: 1.46 million samples, 3 GB a set in a fit) is then fitted in
    chunks that fit, not refused."""
    from ..resources import BASE, fit_bytes, limit

    per = fit_bytes(n_pad * spec.n_channels, spec.layout.size, starts, 1) - BASE
    room = (limit(max_memory) - BASE) // max(per, 1)
    if size <= room:
        return size
    step = 2 * n_dev if n_dev == 1 and threads() > 1 else n_dev
    return max(n_dev, int(room) // step * step)


def fit_batch(sets: Sequence[SampleSet], model: str | Model, loss: str = "wls", max_steps: int = 200,
              chunk: int = 128, progress: bool = True, shard: bool = True, starts: int = 1, seed: int = 0,
              loss_scale: float | None = None, use_weights: bool = True, max_memory=None,
              on_result: Callable[[int, FitResult], None] | None = None, fixed_chunk: bool = False
              ) -> list[FitResult]:
    """Fit many sample sets with the default fit, a chunk of sets per compiled call; results in input order.

    Sets of different channel counts and sizes are grouped into buckets, each
    compiled once.  ``on_result(index, result)`` is called as each result is
    ready (a chunk at a time), for streaming writers.  ``fixed_chunk`` pads
    every call to ``chunk`` sets, also a last, partial one, so that a stream of
    groups of any size reuses one compiled shape.  ``chunk`` is at most the
    sets per call; fewer are taken where that many would not fit in memory.
    (Default 128: 100 cook_torrance sets of 2,500 x 3 take 0.18-0.23 s in one
    chunk of 104 against 0.23-0.30 s in 2 x 56 with 64, alternating.)
    """
    from ..resources import reuse_freed_memory
    from .api import check_memory, check_options, result_of, whole

    model = get_model(model)
    if not sets:
        return []
    check_options("auto", loss, starts, max_steps, seed, loss_scale)
    reuse_freed_memory()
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
    from ..progress import Progress

    results: list = [None] * len(sets)
    bar = Progress(len(sets), f"fitting {model.name}", "set", enabled=progress)
    for (c, n_pad), idx in groups.items():
        spec = Spec(model, c, loss)
        size = max(n_dev, (_chunk_size(len(idx), chunk, fixed_chunk) + n_dev - 1) // n_dev * n_dev)
        if sharding is None and size > 1 and size % 2 and threads() > 1:  # even: two halves side by side
            size += 1
        size = _fitting_size(spec, n_pad, S.FIRST + starts - 1, size, n_dev, max_memory)
        check_memory(spec, n_pad, S.FIRST + starts - 1, size, max_memory)
        extra = from_unit(spec.layout, design(starts - 1, spec.layout.size, seed + 1)) if starts > 1 else None

        def prepare(group):
            return time.perf_counter(), prepare_stack(group, loss, n_pad, use_weights=use_weights,
                                                      loss_scale=loss_scale)

        def fit_part(group, prepared, n_live):
            """The results of the first ``n_live`` sets of ``group`` (a chunk, or a part of one, padded to its
            compiled size with sets that are skipped), every set's a :class:`FitResult`."""
            t0, stacked = prepared
            live = np.arange(len(group)) < n_live
            datas = [one_set(stacked, i) for i in range(n_live)]
            dev = jax.device_put(stacked) if sharding is None else None  # once for the solves and the summary
            outs = batch_search(spec, group, datas, stacked, seed, max_steps, extra, sharding=sharding, on_device=dev,
                                live=live)
            has_sigma = np.array([s.sigma is not None for s in group])
            xs = S.pad_sets(np.stack([o.x for o in outs]), len(group))
            summarize = _batched(summary_fn, spec, "summary")
            summ = summarize(live, xs, dev, has_sigma) if sharding is None else summarize.fn(
                *jax.device_put((live, xs, stacked, has_sigma), sharding))
            summ = {k: np.asarray(v)[:n_live] for k, v in summ.items()}
            # the standard errors, correlations and eigen-decompositions of all sets in one numpy call each
            sd, corr = stderr_and_corr(summ)
            ev, vec = eigen(summ["normal"])
            per = (time.perf_counter() - t0) / n_live
            return [result_of(spec, s, o.x, {k: v[j] for k, v in summ.items()}, o.steps, o.result, method, per,
                              starts, o.costs if len(o.costs) > 1 else (), batch=True, outcome=o,
                              errors=(sd[j], corr[j], (ev[j], vec[j]))) for j, (s, o) in enumerate(zip(group, outs))]

        method = S.method_for(spec, None)
        for begin in range(0, len(idx), size):
            part = idx[begin:begin + size]
            # padded to a full chunk (the same compiled shape every time); each thread a part of the sets from
            # start to end (see _fit_parts)
            done = _fit_parts(prepare, fit_part, [sets[i] for i in part], size,
                              _ways(size) if sharding is None else 1)
            for j, i in enumerate(part):
                results[i] = done[j]
                if on_result is not None:
                    on_result(i, done[j])
            bar.update(len(part))
    bar.close()
    if any(r is None for r in results):  # pragma: no cover - every index belongs to one group
        raise BrdfError("batch fit: a set was not fitted")
    return results
