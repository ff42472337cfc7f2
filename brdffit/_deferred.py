"""JAX, imported the first time brdffit uses it: a fit whose executables are all on disk never does.

``import jax`` takes 0.45 s here, as long as a whole scipy fit in a fresh
process (``benchmarks/cold_start.py``).  A ``brdffit fit`` whose compiled
executables are cached runs them through jaxlib alone (:mod:`brdffit.xrt`), so
brdffit's modules name ``jax`` and ``jax.numpy`` through the stand-ins below:
the real module is imported on the first attribute used (tracing a model,
compiling, rendering), with float64 turned on first.
"""

from __future__ import annotations

import importlib
import os
import sys
import types


def configure() -> None:
    """float64 in JAX (fitting runs in float64): set before JAX is imported, and on it once it is."""
    if "jax" in sys.modules:
        sys.modules["jax"].config.update("jax_enable_x64", True)
    else:  # jax reads its flags' defaults from the environment when it is imported
        os.environ["JAX_ENABLE_X64"] = "1"


class _Module(types.ModuleType):
    """A module that imports ``name`` when one of its attributes is first read, and reads through to it."""

    def __init__(self, name: str):
        super().__init__(name)
        self.__dict__["_module"] = None

    def __getattr__(self, attr):
        mod = self.__dict__["_module"]
        if mod is None:
            if attr.startswith("__"):  # copy, pickle and inspect probing: no import for that
                raise AttributeError(attr)
            configure()
            mod = self.__dict__["_module"] = importlib.import_module(self.__name__)
        # read through every time, not copied: a later submodule (jax.experimental) or a patched attribute (a
        # test's) is the module's own (the cost, well under a microsecond a read, is not measurable in a trace)
        return getattr(mod, attr)


jax = _Module("jax")
jnp = _Module("jax.numpy")
jsp_special = _Module("jax.scipy.special")
