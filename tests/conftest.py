import os
import subprocess
import sys

import numpy as np
import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

import brdffit  # noqa: E402  (turns on float64)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def random_dirs(rng, n, upper=True):
    """Uniform directions on the (upper) hemisphere, (n, 3)."""
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    if upper:
        v[:, 2] = np.abs(v[:, 2])
    return v


def interior_params(model, rng, n_channels=None):
    """Random parameters strictly inside the bounds (log-uniform for log-scale ones, capped for sanity)."""
    out = {}
    for s in model.params:
        lo, hi = s.lower, s.upper
        if s.log_scale:
            lo, hi = max(lo, 1e-2), min(hi, 200.0)
            v = np.exp(rng.uniform(np.log(lo), np.log(hi)))
        else:
            hi = min(hi, 5.0)
            v = rng.uniform(lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo))
        if s.per_channel and n_channels:
            v = v * np.linspace(0.6, 1.0, n_channels)
        out[s.name] = v
    return out


def run_cli(*args, cwd=None, timeout=300):
    """Run ``brdffit`` as a user would; returns CompletedProcess with text output."""
    return subprocess.run([sys.executable, "-m", "brdffit.cli.main", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd or ROOT, timeout=timeout)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture(autouse=True, scope="module")
def _bounded_compiled_code():
    """Forget the compiled functions after each test module: the suite compiles hundreds of kernels, and
    LLVM maps each into memory (the kernel's limit of memory maps is 65,530)."""
    yield
    from brdffit.fitting import solvers

    solvers.clear()
