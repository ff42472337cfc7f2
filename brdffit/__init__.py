"""brdffit: fit analytic BRDF models to gonioreflectometer data, with posteriors and a preview renderer.

Importing brdffit turns on float64 in JAX (``jax_enable_x64``): fitting runs
in float64.  float32 inputs stay float32 wherever they are used (the
renderer and the float32 columns of the benchmark).
"""

from __future__ import annotations

import os

import jax

jax.config.update("jax_enable_x64", True)


def _cache_root() -> str | None:
    """brdffit's cache folder (``BRDFFIT_CACHE_DIR``, else the user's cache), None when switched off.

    It holds compiled executables and exported modules (:mod:`brdffit.aot`), used only while the folder is
    the user's own.
    """
    if os.environ.get("BRDFFIT_NO_CACHE"):
        return None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.environ.get("BRDFFIT_CACHE_DIR") or os.path.join(base, "brdffit")


from .angles import to_dirs as spherical_to_dir  # noqa: E402
from .errors import BrdfError  # noqa: E402
from .models import Model, Param, get_model, list_models, sum_of  # noqa: E402
from .params import Layout, parse_assignments  # noqa: E402

__version__ = "0.1.0"

from . import aot  # noqa: E402

aot.configure()


def __getattr__(name):
    # Heavy parts load on first use: `import brdffit` stays cheap for the CLI.
    lazy = {
        "fit": ("fitting", "fit"),
        "FitResult": ("results", "FitResult"),
        "load_fit": ("results", "load_fit"),
        "save_fit": ("results", "save_fit"),
        "SampleSet": ("samples", "SampleSet"),
        "load_samples": ("io", "load_samples"),
        "render": ("render", "render"),
        "viewer": ("viewer", "viewer"),
        "export": ("export", "export"),
        "Planner": ("plan", "Planner"),
    }
    if name in lazy:
        import importlib

        mod, attr = lazy[name]
        return getattr(importlib.import_module(f".{mod}", __name__), attr)
    raise AttributeError(f"module 'brdffit' has no attribute '{name}'")


__all__ = ["BrdfError", "Layout", "Model", "Param", "get_model", "list_models", "parse_assignments",
           "spherical_to_dir", "sum_of", "fit", "FitResult", "SampleSet", "load_fit", "load_samples", "render",
           "save_fit", "viewer", "Planner"]
