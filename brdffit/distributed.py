"""Past one machine: a folder's files as tasks on a Dask cluster (or any ``concurrent.futures`` executor).

Each task is one chunk of input files, fitted by :func:`brdffit.folder.fit_files`
on a worker: the same compiled chunks as a single process (the executables are
loaded from brdffit's cache on each worker), the same fit files, written
atomically into the shared output folder.  The cluster's scheduler owns the
tasks: when a worker dies, the scheduler runs its tasks again on another one
(Dask reschedules the tasks of a lost worker; a nanny restarts the worker),
and since every output is written whole or not at all, nothing is lost and
nothing is half-written.

Why Dask, not Ray (measured here, ``benchmarks/distributed.py``, medians of 3
fresh processes, Dask 2026.11.0 against Ray 2.60.0): a local cluster of two
one-thread workers starts in 0.45 s against Ray's 2.46 s and stops in 0.17 s
against 1.35 s (a whole import-start-run-stop cycle 1.3 s against 4.4 s);
Ray's per-task overhead is lower (200 empty tasks 0.24 s against 0.37 s), but
the tasks here are coarse (a chunk of files, seconds each), so 0.7 ms a task
does not matter while start-up does.  Dask's distributed is also a pure-Python
wheel beside dask; Ray is a large wheel with its own raylet and object store.

A real cluster: start a scheduler (``dask scheduler``) and workers
(``BRDFFIT_THREADS=1 dask worker tcp://SCHEDULER:8786 --nthreads 1``, one per core, each with
brdffit installed and the sample and output folders mounted at the same
paths), then ``brdffit fit FOLDER -o OUT --scheduler tcp://SCHEDULER:8786``.
``--workers N`` starts a local cluster of N worker processes instead.
"""

from __future__ import annotations

from typing import Callable, Sequence


def local_cluster(workers: int, max_memory=None):
    """A Dask client on a local cluster of ``workers`` processes of one thread each; their memory is estimated
    first (:func:`~brdffit.resources.worker_bytes`), so that too many for the machine are refused at once rather than
    started for minutes and then failing."""
    from .fitting.api import whole
    from .resources import check, worker_bytes

    whole("workers", workers)
    check(worker_bytes(workers), f"a local cluster of {workers:,} worker processes", "workers", max_memory)
    from distributed import Client, LocalCluster

    # one worker per core: its batches run their compiled calls in one thread (not one per core each)
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                           env={"BRDFFIT_THREADS": "1"})
    return Client(cluster)


def connect(address: str):
    """A Dask client of the scheduler at ``address`` (``tcp://host:8786``)."""
    from distributed import Client

    return Client(address)


def _is_dask(executor) -> bool:
    return type(executor).__module__.startswith("distributed")


def run_tasks(executor, task: Callable, src: str, names: Sequence[str], out: str, options, chunk: int,
              progress: Callable[[int], None] | None = None) -> list[dict]:
    """Run ``task(src, names, out, options, chunk)`` (:func:`brdffit.folder.fit_files`) on ``executor`` for
    chunks of ``chunk`` names; the summary rows of all of them."""
    fit_files = task
    tasks = [list(names[i:i + chunk]) for i in range(0, len(names), chunk)]
    if _is_dask(executor):
        from distributed import as_completed

        futures = [executor.submit(fit_files, src, t, out, options, chunk, pure=False, retries=2) for t in tasks]
    else:
        from concurrent.futures import as_completed

        futures = [executor.submit(fit_files, src, t, out, options, chunk) for t in tasks]
    sizes = {f: len(t) for f, t in zip(futures, tasks)}
    rows: list[dict] = []
    for f in as_completed(futures):
        rows.extend(f.result())
        if progress:
            progress(sizes[f])
    return rows
