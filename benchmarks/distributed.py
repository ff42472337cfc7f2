"""Dask against Ray for brdffit's tasks: start a local two-worker cluster, run tasks, shut down.

    python benchmarks/distributed.py [--tasks 200] [--repeat 3]

Each engine runs in a fresh process of its own (so imports count), three phases timed:
``import`` (the engine's module), ``start`` (a local cluster of two one-thread worker processes and a
client), ``first`` (one empty task, round trip: the workers' first task), ``tasks`` (``--tasks`` empty tasks
submitted at once and gathered: the per-task overhead) and ``stop``.  An engine that is not installed is
reported as such (Ray is not a dependency of brdffit: install it in a scratch environment to compare,
``pip install ray``).  Prints one row per engine and run, and the medians.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys

DASK = r"""
import json, time
t0 = time.perf_counter()
from distributed import Client, LocalCluster
t1 = time.perf_counter()
cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
client = Client(cluster)
t2 = time.perf_counter()
client.submit(lambda: 0, pure=False).result()
t3 = time.perf_counter()
futures = [client.submit(lambda i: i, i, pure=False) for i in range(N)]
assert sum(client.gather(futures)) == N * (N - 1) // 2
t4 = time.perf_counter()
client.close(); cluster.close()
t5 = time.perf_counter()
print(json.dumps({"import": t1 - t0, "start": t2 - t1, "first": t3 - t2, "tasks": t4 - t3, "stop": t5 - t4}))
"""

RAY = r"""
import json, time
t0 = time.perf_counter()
import ray
t1 = time.perf_counter()
ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
t2 = time.perf_counter()
@ray.remote(num_cpus=1)
def f(i):
    return i
ray.get(f.remote(0))
t3 = time.perf_counter()
assert sum(ray.get([f.remote(i) for i in range(N)])) == N * (N - 1) // 2
t4 = time.perf_counter()
ray.shutdown()
t5 = time.perf_counter()
print(json.dumps({"import": t1 - t0, "start": t2 - t1, "first": t3 - t2, "tasks": t4 - t3, "stop": t5 - t4}))
"""

PHASES = ("import", "start", "first", "tasks", "stop")


def run(python: str, code: str, n: int) -> dict | str:
    out = subprocess.run([python, "-c", f"N = {n}\n" + code], capture_output=True, text=True, timeout=600)
    if out.returncode != 0:
        last = (out.stderr.strip().splitlines() or ["failed"])[-1]
        return f"failed: {last}"
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--python", default=sys.executable, help="the interpreter whose Dask and Ray are compared")
    a = ap.parse_args(argv)
    medians = {}
    for name, code in (("dask", DASK), ("ray", RAY)):
        rows = []
        for i in range(a.repeat):
            r = run(a.python, code, a.tasks)
            print(name, i, r if isinstance(r, str) else " ".join(f"{k} {v:.3f}s" for k, v in r.items()),
                  flush=True)
            if isinstance(r, str):
                break
            rows.append(r)
        if rows:
            medians[name] = {k: statistics.median(r[k] for r in rows) for k in PHASES}
    print(f"\n| engine | import s | start s | first task s | {a.tasks} tasks s | stop s | total s |")
    print("|---|---|---|---|---|---|---|")
    for name in ("dask", "ray"):
        if name not in medians:
            print(f"| {name} | not run (not installed or failed) | | | | | |")
            continue
        m = medians[name]
        print(f"| {name} | " + " | ".join(f"{m[k]:.2f}" for k in PHASES) + f" | {sum(m.values()):.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
