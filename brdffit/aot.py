"""Exported (ahead-of-time traced) solvers, kept on disk between processes.

JAX's persistent compilation cache skips XLA compilation in a new process,
but not Python tracing, and tracing the variable-projection solver took
about 3 s of a 5 s cold ``brdffit fit`` here (measured with cProfile).
:func:`cached` therefore stores each jitted function as a serialized
``jax.export.Exported`` (StableHLO) keyed by the function's name, the
argument shapes and dtypes, the jax version and a hash of brdffit's own
source, so a later process deserializes it instead of tracing it; its
compilation is then a persistent-cache hit.  Any change to brdffit's code
changes the key.  Only built-in models are cached (a user-defined model with
a built-in's name must never hit a stale entry).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import jax

from . import _cache_root


def _source_hash() -> str:
    h = hashlib.sha256(jax.__version__.encode())
    for p in sorted(Path(__file__).parent.rglob("*.py")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:20]


_SOURCE = None


def _key(name: str, sig) -> str:
    global _SOURCE
    if _SOURCE is None:
        _SOURCE = _source_hash()
    return hashlib.sha256(repr((name, str(sig[0]), sig[1], _SOURCE)).encode()).hexdigest()[:32]


class cached:
    """Wrap a jitted function so that each argument signature is traced once per machine, not per process."""

    def __init__(self, name: str, fn, enabled: bool = True):
        self.name, self.fn = name, fn
        root = _cache_root()
        self.dir = None if (root is None or not enabled) else os.path.join(root, "export")
        self._calls = {}

    def __call__(self, *args):
        if self.dir is None:
            return self.fn(*args)
        leaves, tree = jax.tree_util.tree_flatten(args)
        sig = (tree, tuple((a.shape, a.dtype) for a in leaves))  # cheap, hashable: the in-process key
        call = self._calls.get(sig)
        if call is None:
            call = self._calls[sig] = self._load_or_export(_key(self.name, sig), args)
        return call(*args)

    def _load_or_export(self, key, args):
        from jax import export

        path = os.path.join(self.dir, key + ".bin")
        try:
            with open(path, "rb") as f:
                exp = export.deserialize(bytearray(f.read()))
        except Exception:  # noqa: BLE001 - missing, truncated or from another jax: trace it anew
            exp = export.export(self.fn)(*args)
            try:
                from .atomic import write_bytes

                os.makedirs(self.dir, exist_ok=True)
                write_bytes(path, exp.serialize())
            except OSError:
                pass  # a read-only cache folder only costs the tracing
        return jax.jit(exp.call)
