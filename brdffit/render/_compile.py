"""Counting compilations: every jitted kernel of the renderer bumps a counter when it is traced.

JAX traces a jitted function once per new combination of static arguments and
input shapes, and compiles exactly then, so the number of traces is the number
of compilations in this process (a compilation may be served from the
persistent XLA cache on disk, but it is still a new kernel for this process).
"""

from __future__ import annotations

import collections
import functools

#: kernel name -> times traced in this process
TRACES: collections.Counter = collections.Counter()


def counted(name: str):
    """Decorator for the Python function that ``jax.jit`` traces."""

    def wrap(fn):
        @functools.wraps(fn)
        def inner(*args, **kwargs):
            TRACES[name] += 1
            return fn(*args, **kwargs)

        return inner

    return wrap


def compile_count() -> int:
    """Total traces (= compilations) of renderer kernels in this process."""
    return sum(TRACES.values())
