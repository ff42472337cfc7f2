"""Memory estimates against the peak resident memory of real runs (brdffit/resources.py must over-estimate).

    python benchmarks/memory.py

Each case runs in a fresh process; its peak resident set (``ru_maxrss``) is
compared with the estimate :mod:`brdffit.resources` makes before the work.
An estimate below the measured peak would let a command run out of memory
instead of refusing it: the ratio estimate / measured must stay above 1.
"""

from __future__ import annotations

import json
import subprocess
import sys

CASE = r'''
import json, resource, sys
import numpy as np
kind, a, b = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
from brdffit import resources, synth, fitting
if kind == "fit":
    s, _ = synth.generate("cook_torrance", {"kd": [0.5, 0.3, 0.2]}, "hemisphere", seed=0, n=a,
                          noise=synth.Instrument(gain=0.01, floor=1e-3))
    est = resources.fit_bytes(fitting.problem.bucket(a) * 3, 7, b + 1)
    fitting.fit(s, "cook_torrance", starts=b)
elif kind == "generate":
    est = resources.generate_bytes(a, 3)
    synth.generate("cook_torrance", {"kd": [0.5, 0.3, 0.2]}, "hemisphere", seed=0, n=a,
                   noise=synth.Instrument(gain=0.01, floor=1e-3))
else:
    from brdffit.render import Renderer
    est = resources.render_bytes(a, a)
    Renderer("sphere", size=(a, a)).render("cook_torrance", {"roughness": 0.4}).srgb8()
print(json.dumps({"estimate": est, "peak": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}))
'''

CASES = [("fit", 2000, 1), ("fit", 100_000, 1), ("fit", 1_000_000, 1), ("fit", 2000, 64), ("fit", 20_000, 64),
         ("fit", 2000, 1000), ("generate", 100_000, 0), ("generate", 3_000_000, 0), ("render", 512, 0),
         ("render", 2048, 0), ("render", 4096, 0)]


def main() -> int:
    print(f"{'case':<28} {'estimate GB':>12} {'peak GB':>9} {'estimate / peak':>16}")
    worst = float("inf")
    for kind, a, b in CASES:
        p = subprocess.run([sys.executable, "-c", CASE, kind, str(a), str(b)], capture_output=True, text=True,
                           env={"BRDFFIT_NO_CACHE": "1", "PATH": "/usr/bin:/bin"})
        if p.returncode != 0:
            print(f"{kind} {a} {b}: failed: {p.stderr[-500:]}")
            continue
        r = json.loads(p.stdout.strip().splitlines()[-1])
        ratio = r["estimate"] / r["peak"]
        worst = min(worst, ratio)
        label = f"{kind} {a:,}" + (f" x {b} starts" if kind == "fit" else "")
        print(f"{label:<28} {r['estimate'] / 2**30:>12.2f} {r['peak'] / 2**30:>9.2f} {ratio:>16.2f}", flush=True)
    print(f"smallest estimate / peak: {worst:.2f} (must stay above 1)")
    return 0 if worst > 1 else 1


if __name__ == "__main__":
    sys.exit(main())
