"""Cached executables run by jaxlib's XLA runtime alone: a ``brdffit fit`` whose executables are on disk never
imports JAX.

Why our own: ``import jax`` took 0.45 s of a 0.7 s cold ``brdffit fit``
(``benchmarks/cold_start.py``), longer than the whole scipy script it is
measured against, and a compiled executable needs none of it to run: jaxlib's
client (0.1 s with numpy) loads, feeds and runs it.  Next to each executable
it compiles, :mod:`brdffit.aot` writes an entry of this module: the XLA
executable's bytes, which of the flattened arguments it takes, the shapes and
dtypes of its results and their structure (dicts, tuples, a
:class:`~brdffit.fitting.solution.Solution`).  A process that has not imported
JAX runs such an entry here: the arguments (numpy arrays, Python scalars,
nested in dicts and tuples as JAX would flatten them) go to the device, the
results come back as numpy arrays in the same structure.

This uses jaxlib's client API below JAX's (jax and jaxlib are bounded to 0.10 in
``pyproject.toml``); anything it cannot do (another jaxlib, an entry it cannot
read, arguments it does not expect) returns None or raises :class:`Unusable`,
and the caller goes to JAX, quietly.  The tests hold its results equal to
JAX's, bit for bit.  ``BRDFFIT_NO_XRT=1`` turns it off.
"""

from __future__ import annotations

import ctypes
import functools
import os
import pickle
import sys

import numpy as np

#: entry format; an entry of another version is not read
VERSION = 1


class Unusable(Exception):
    """This runtime cannot run the call: JAX must."""


def wanted() -> bool:
    """Whether calls should come here: JAX is not imported (once it is, its own dispatch serves better)."""
    return "jax" not in sys.modules and not os.environ.get("BRDFFIT_NO_XRT")


class _Aval:
    """What jaxlib's array constructors read of an abstract value."""

    __slots__ = ("shape", "dtype", "weak_type", "ndim")

    def __init__(self, shape, dtype):
        self.shape, self.dtype, self.weak_type, self.ndim = tuple(shape), np.dtype(dtype), False, len(shape)


@functools.lru_cache(maxsize=1)
def _runtime():
    """jaxlib's CPU client, its device, and a single-device sharding jaxlib accepts; None where jaxlib differs."""
    try:
        from jaxlib import _hlo, utils
        from jaxlib import _jax as xj

        if "TF_CPP_MIN_LOG_LEVEL" not in os.environ:  # as quiet as JAX's client: warnings and errors only
            utils.absl_set_min_log_level(1)
        client = xj.get_tfrt_cpu_client(asynchronous=False)
        device = client.devices()[0]
        replicated = _hlo.HloSharding.replicate()
        devices = xj.DeviceList((device,))

        class Sharding(xj.SingleDeviceSharding):  # what jaxlib asks of a sharding when it puts an array
            memory_kind = None

            @property
            def _internal_device_list(self):
                return devices

            def _to_xla_hlo_sharding(self, num_dimensions):
                return replicated

        return xj, client, device, Sharding(device), devices
    except Exception:  # noqa: BLE001 - another jaxlib: JAX serves every call
        return None


def runtime_parts() -> tuple[str, ...] | None:
    """What :func:`brdffit.aot.runtime_key` reads from JAX, read without it (the same strings), or None."""
    rt = _runtime()
    if rt is None:
        return None
    from importlib.metadata import version

    _, client, device, _, _ = rt
    return (version("jax"), version("jaxlib"), "True", client.platform, device.device_kind, str(len(client.devices())))


def flatten(tree, leaves: list) -> str:
    """JAX's flattening of the argument types brdffit passes (dicts by sorted key, tuples, lists, named tuples,
    None as no leaf): appends the leaves, returns the structure as a string."""
    if tree is None:
        return "N"
    if isinstance(tree, dict):
        return "{" + ",".join(f"{k!r}:{flatten(tree[k], leaves)}" for k in sorted(tree)) + "}"
    if isinstance(tree, tuple) and hasattr(tree, "_fields"):
        return type(tree).__name__ + "(" + ",".join(flatten(v, leaves) for v in tree) + ")"
    if isinstance(tree, (tuple, list)):
        inner = ",".join(flatten(v, leaves) for v in tree)
        return f"({inner})" if isinstance(tree, tuple) else f"[{inner}]"
    leaves.append(tree)
    return "*"


def signature(args) -> tuple:
    """The structure, shapes and dtypes of ``args``, as this runtime keys its entries."""
    leaves: list = []
    tree = flatten(args, leaves)
    return tree, tuple((tuple(np.shape(a)), (a.dtype if hasattr(a, "dtype") else np.asarray(a).dtype).str)
                       for a in leaves)


def entry(compiled, args) -> bytes | None:
    """The entry of a compiled JAX function for ``args`` (arrays or shapes), or None where this runtime could
    not run it (arguments it does not flatten as JAX does, LAPACK kernels, a jaxlib without the API)."""
    try:
        import jax

        own: list = []
        flatten(args, own)
        leaves = signature(args)[1]
        theirs = jax.tree_util.tree_leaves(args)
        if len(own) != len(theirs) or any(a is not b for a, b in zip(own, theirs)):
            return None
        ex = compiled._executable
        xla = ex.xla_executable
        kept = sorted(ex._kept_var_idx)
        outs = jax.tree_util.tree_leaves(compiled.out_info)
        tree = compiled.out_tree.unflatten(list(range(len(outs))))
        return pickle.dumps({
            "version": VERSION, "raw": xla.client.serialize_executable(xla), "kept": kept,
            "in": [leaves[i] for i in kept],
            "out": [(tuple(o.shape), np.dtype(o.dtype).str) for o in outs], "tree": tree},
            protocol=pickle.HIGHEST_PROTOCOL)
    except Exception:  # noqa: BLE001 - nothing written: JAX serves this function
        return None


class Executable:
    """An entry, loaded: call it as the JAX function it was compiled from (numpy results)."""

    def __init__(self, blob: bytes):
        rt = _runtime()
        if rt is None:
            raise Unusable("no runtime")
        e = pickle.loads(blob)
        if e.get("version") != VERSION:
            raise Unusable("entry version")
        self._xj, _, self._device, self._sharding, devices = rt
        self._exe = rt[1].deserialize_executable(e["raw"], executable_devices=devices)
        self._kept, self._in, self._out, self._tree = e["kept"], e["in"], e["out"], e["tree"]
        self._handlers = [self._xj.array_result_handler(_Aval(s, d), self._sharding, True, _skip_checks=True)
                          for s, d in self._out]

    def _put(self, value, shape, dtype):
        a = np.asarray(value, dtype=dtype, order="C")  # (np.ascontiguousarray makes a scalar 1-d)
        if a.shape != shape:
            raise Unusable("shape")
        xj = self._xj
        return a, xj.batched_device_put(_Aval(shape, dtype), self._sharding, [a], [self._device], True, False,
                                        xj.HostBufferSemantics.ZERO_COPY, True)

    @staticmethod
    def _get(array, shape, dtype) -> np.ndarray:
        array.block_until_ready()
        dtype = np.dtype(dtype)
        n = int(np.prod(shape, dtype=np.int64))
        if n == 0:
            return np.empty(shape, dtype)
        raw = (ctypes.c_char * (n * dtype.itemsize)).from_address(array.unsafe_buffer_pointer())
        return np.frombuffer(raw, dtype, n).reshape(shape).copy()

    def __call__(self, *args):
        leaves: list = []
        flatten(args, leaves)
        held = [self._put(leaves[i], s, d) for i, (s, d) in zip(self._kept, self._in)]
        results = self._exe.execute_sharded([b for _, b in held]).consume_with_handlers(self._handlers)
        values = [self._get(r, s, d) for r, (s, d) in zip(results, self._out)]
        del held  # the inputs stay alive (zero-copy) until the results are read
        return _unflatten(self._tree, values)


def _unflatten(tree, values):
    if isinstance(tree, int):
        return values[tree]
    if isinstance(tree, dict):
        return {k: _unflatten(v, values) for k, v in tree.items()}
    if isinstance(tree, tuple) and hasattr(tree, "_fields"):
        return type(tree)(*(_unflatten(v, values) for v in tree))
    if isinstance(tree, (tuple, list)):
        return type(tree)(_unflatten(v, values) for v in tree)
    if tree is None:
        return None
    raise Unusable(f"result structure {type(tree).__name__}")


def load(path: str) -> Executable | None:
    """The entry at ``path``, loaded, or None (missing, unreadable, of another runtime)."""
    try:
        with open(path, "rb") as f:
            return Executable(f.read())
    except Exception:  # noqa: BLE001 - JAX serves it
        return None
