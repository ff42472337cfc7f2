"""Reading speed of the sample readers against plain numpy, measured in the same run.

    python benchmarks/io_speed.py [--rows 1000000] [--repeat 3]

Writes a CSV of ``--rows`` rows (4 angles, r, g, b, and their sigma; 9 digits)
and a full MERL file to a temporary folder, then times ``read_csv`` against
``numpy.loadtxt`` on the same file, and ``read_merl`` against ``numpy.fromfile``.
The readers do more than the baselines (validation, directions, mask,
weights); the ratio says what that costs.  Best of ``--repeat`` runs.  Also
run by nothing in the tests: speed is measured here, not asserted.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from brdffit import io as bio
from brdffit.samples import SampleSet


def best(fn, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", type=int, default=1_000_000)
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args(argv)
    rng = np.random.default_rng(0)
    n = args.rows
    with tempfile.TemporaryDirectory() as tmp:
        csv, merl = Path(tmp) / "big.csv", Path(tmp) / "full.binary"
        s = SampleSet.from_angles(rng.uniform(0, 1.5, n), rng.uniform(-3, 3, n), rng.uniform(0, 1.5, n),
                                  rng.uniform(-3, 3, n), rng.uniform(0, 2, (n, 3)),
                                  sigma=rng.uniform(0.01, 0.1, (n, 3)), channels=("r", "g", "b"))
        t = time.perf_counter()
        bio.write_csv(csv, s)
        t_write = time.perf_counter() - t
        table = rng.uniform(0, 3, (3, bio.MERL_SIZE))
        t = time.perf_counter()
        bio.write_merl(merl, table)
        t_wmerl = time.perf_counter() - t

        t_csv = best(lambda: bio.read_csv(csv), args.repeat)
        t_loadtxt = best(lambda: np.loadtxt(csv, delimiter=",", comments="#", skiprows=1), args.repeat)
        t_merl_cold = best(lambda: (bio._merl_grid.cache_clear(), bio.read_merl(merl)), args.repeat)
        t_merl = best(lambda: bio.read_merl(merl), args.repeat)  # bin directions cached from the last call
        t_fromfile = best(lambda: np.fromfile(merl, "<f8", offset=12), args.repeat)
        mb = csv.stat().st_size / 1e6
    print(f"CSV, {n} rows ({mb:.0f} MB): write_csv {t_write:.2f} s")
    print(f"  read_csv       {t_csv:.2f} s")
    print(f"  numpy.loadtxt  {t_loadtxt:.2f} s   ratio {t_csv / t_loadtxt:.2f}")
    print(f"MERL, {bio.MERL_SIZE} bins x 3 ({bio.MERL_BYTES / 1e6:.0f} MB): write_merl {t_wmerl:.2f} s")
    print(f"  read_merl      {t_merl_cold:.2f} s first call, {t_merl:.2f} s with the bin directions cached")
    print(f"  numpy.fromfile {t_fromfile:.3f} s   ratio {t_merl_cold / t_fromfile:.1f}")


if __name__ == "__main__":
    main()
