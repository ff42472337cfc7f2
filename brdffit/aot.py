"""Compiled executables kept on disk between processes: a cold command skips tracing, lowering and compiling.

A cold ``brdffit fit`` spent most of its time not computing but preparing
code: tracing the solvers (3 s of 5 s, measured with cProfile), then lowering
and compiling them again on every run even with JAX's persistent cache and
exported StableHLO (0.6 s).  :class:`cached` therefore serializes each
compiled executable (``jax.experimental.serialize_executable``) under a key
made of the function's name, its argument signature (tree, shapes, dtypes,
weak types) and :func:`runtime_key` (jax and jaxlib versions, backend and
device, the CPU's features, ``XLA_FLAGS``, float64 mode and a hash of brdffit's
own source), and a later process loads it in about a millisecond.

The cache is safe to share and to lose: entries are written atomically (a
reader never sees half a file; concurrent processes at worst compile twice);
an entry that cannot be read, from a crash or another version, is replaced
by a fresh compile, not warned about on every run (JAX's own persistent
cache, measured here, warns and recompiles each time and never replaces it,
so brdffit does not use it); a read-only or missing cache folder only makes
every run compile, quietly.  ``BRDFFIT_CACHE_DIR`` moves the cache,
``BRDFFIT_NO_CACHE=1`` turns it off.  The entries are pickles of XLA
executables: like JAX's cache, a cache folder is trusted as the user's own.

A process that finds no executable must compile one, and before this trace and
lower the function (0.3-1 s each, in Python, while the other core compiles).
:func:`brdffit.prebuild.build` (``python -m brdffit.prebuild``, run by ``scripts/setup.sh``) exports
the functions of the built-in models' default fits once, as StableHLO with the
sample and start counts symbolic (``jax.export`` shape polymorphism), so that a
first run lowers the stored module instead of tracing.  A function whose code
needs concrete sizes is left to trace; a stale or corrupt module is traced
around, quietly.

Beside each executable it compiles, :class:`cached` writes an entry of
:mod:`brdffit.xrt`, which jaxlib's runtime runs without JAX: a process that has
not imported JAX (a warm ``brdffit fit``) calls those, and imports JAX only for
what is not on disk (:mod:`brdffit._deferred`).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import pickle
import platform
import shutil
import threading
from pathlib import Path

from . import _cache_root, xrt
from ._deferred import jax


def _cpu_features() -> str:
    """What the compiled code may use of this CPU: an executable built for another CPU must not load here."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _digest(*parts: str) -> str:
    """A hash of ``parts`` and of brdffit's own source."""
    h = hashlib.sha256()
    for part in parts:
        h.update(part.encode())
        h.update(b"\0")
    for p in sorted(Path(__file__).parent.rglob("*.py")):
        h.update(str(p.relative_to(Path(__file__).parent)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def _key(*parts: str) -> str:
    """A hash of ``parts``, jax's and jaxlib's versions, float64 mode and brdffit's own source."""
    import jaxlib

    return _digest(jax.__version__, jaxlib.__version__, str(jax.config.jax_enable_x64), *parts)


@functools.lru_cache(maxsize=1)
def runtime_key() -> str:
    """Everything an executable depends on besides its own function and arguments: :func:`_key` and the device,
    the CPU's features and ``XLA_FLAGS``.  Before JAX is imported the same strings are read from jaxlib
    (:func:`brdffit.xrt.runtime_parts`), so that a process that never imports JAX finds the same entries."""
    local = (_cpu_features(), os.environ.get("XLA_FLAGS", ""))
    parts = xrt.runtime_parts() if xrt.wanted() else None
    if parts is not None:
        return _digest(*parts, *local)
    dev = jax.devices()[0]
    return _key(jax.default_backend(), dev.device_kind, str(len(jax.devices())), *local)


def signature(args) -> tuple:
    """The argument signature an executable is specialised on (hashable, cheap)."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    # dtype objects, not their names: str(dtype) was most of this function's time, on every call of a fit
    return tree, tuple((getattr(a, "shape", ()), a.dtype if hasattr(a, "dtype") else type(a).__name__,
                        bool(getattr(a, "weak_type", False))) for a in leaves)


def to_device(tree):
    """``tree`` on the device for the compiled calls of one fit (JAX's arrays), or as it is where JAX is not
    imported (brdffit.xrt copies each call's arguments: for one fit of ordinary size cheaper than JAX's import)."""
    return tree if xrt.wanted() else jax.device_put(tree)


#: runtime folders kept: this build's and the three used most recently (another environment, the last release)
KEEP = 4


def folder() -> str | None:
    """This build's folder of executables: one per :func:`runtime_key`, so that old builds' entries can go."""
    root = _cache_root()
    return None if root is None else os.path.join(root, "executables", runtime_key()[:16])


_TOUCHED: set = set()


def _touch(current: str) -> None:
    """Mark this build's folder used (its mtime) once per process, and remove the folders of all but the KEEP - 1
    other builds used last, and entries of the flat layout from before folders: the cache grew by every
    executable of every brdffit and jax build (2.8 GB here).  A race with another process costs a recompile."""
    if current in _TOUCHED:
        return
    _TOUCHED.add(current)
    try:
        os.utime(current)
        parent = os.path.dirname(current)
        entries = [e for e in os.scandir(parent) if e.path != current]
        builds = sorted((e for e in entries if e.is_dir(follow_symlinks=False)), key=lambda e: e.stat().st_mtime,
                        reverse=True)
        for e in builds[KEEP - 1:]:
            shutil.rmtree(e.path, ignore_errors=True)
        for e in entries:
            if e.is_file(follow_symlinks=False) and e.name.endswith(".bin"):
                os.unlink(e.path)
    except OSError:
        pass


#: exported StableHLO modules of the built-in models' fit functions, built at install (``python -m brdffit.prebuild``,
#: run by scripts/setup.sh): portable (no CPU or device in their key), each serves every sample count
EXPORTS = os.environ.get("BRDFFIT_EXPORTS") or str(Path(__file__).parent / "_exported")
#: while :func:`building` runs: (function name, outcome, module file name) of each function prepared
_BUILT: list | None = None


@contextlib.contextmanager
def building():
    """Build mode: :meth:`cached.prepare` exports its function (symbolic leading axes) instead of compiling it.
    Yields the list of (function name, outcome, module file name) it fills."""
    global _BUILT
    _BUILT = []
    try:
        yield _BUILT
    finally:
        _BUILT = None


def exporting() -> bool:
    """Whether this process is building the exported modules (:func:`building`): every function a fit may call
    is prepared then, not only those its first start needs."""
    return _BUILT is not None


@functools.lru_cache(maxsize=1)
def export_key() -> str:
    """What an exported module depends on: :func:`_key` alone (no device: StableHLO is portable)."""
    return _key()


#: run once before the first module is exported or read (a result type's serialization, registered with JAX)
EXPORT_HOOKS: list = []
_HOOKS_LOCK = threading.Lock()  # compile threads read modules too: none reads one before the hooks have run


def _export_ready() -> None:
    with _HOOKS_LOCK:
        while EXPORT_HOOKS:
            EXPORT_HOOKS.pop(0)()


_POOL = None


def _pool():
    """Two threads: XLA compiles and loads executables outside the GIL, so two run at once on two cores."""
    global _POOL
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(max_workers=2, thread_name_prefix="brdffit-compile")
    return _POOL


#: XLA options every executable of brdffit's is compiled with, beside a function's own: the CPU backend's
#: older loop emitters instead of its MLIR fusion emitters.  Measured (compile of a default fit's solve, scan
#: and summary, one process each, alternating): cook_torrance 2.27 and 2.28 s against 1.12 and 1.29 s, ggx
#: 3.03 and 3.04 s against 1.62 and 1.77 s, beckmann 3.33 and 3.91 s against 2.22 and 2.03 s; the warm runs of
#: the executables are within noise of each other (docs/benchmarks.md, Cold start).  Part of the cache key
#: (brdffit's source is).  Only CPU compiles get the CPU backend's options.
COMPILE_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


def _with_axis(shape, axis: int, size) -> tuple:
    """``shape`` with its ``axis`` replaced by ``size`` (a symbol, or "*" in a key)."""
    shape = list(shape)
    shape[axis] = size
    return tuple(shape)


class cached:
    """A jitted function whose compiled executables persist on disk, one per argument signature.

    Call it with positional arguments (pytrees of arrays).  :meth:`prepare`
    starts loading or compiling the executable for some arguments in the
    background, so that a command can get several ready at once (measured: a
    first fit's three compilations overlap on two cores).  ``enabled=False``
    (or no cache folder) leaves it a plain jitted function.  ``options`` are
    XLA options for this function's compilation alone (part of its key).
    ``poly`` are the positions of the arguments whose leading axis (samples,
    starts) may be any size, or (position, axis) for another axis: their exported
    module (:mod:`brdffit.prebuild`) serves every size, and a first run compiles
    it without tracing.
    """

    def __init__(self, name: str, fn=None, enabled: bool = True, options: dict | None = None, poly: tuple = (),
                 build=None):
        self.name, self._fn, self._build = name, fn, build  # build: makes fn (a jitted function) when first needed
        self.enabled = enabled
        # position -> the axis of its arrays that is symbolic (an int position: the leading one)
        self.poly = {(p if isinstance(p, int) else p[0]): (0 if isinstance(p, int) else p[1]) for p in poly}
        if options:
            self.name = f"{name}/xla:{sorted(options.items())}"
        self.options = {**COMPILE_OPTIONS, **(options or {})}
        self._calls: dict = {}
        self._lite: dict = {}  # brdffit.xrt executables by their signature (None: not on disk)
        self._lock = threading.Lock()  # threads calling one new signature at once (a batch's halves) compile it once
        self._prepared: set = set()  # keys of prepare_once

    @property
    def fn(self):
        """The jitted function (built on first use: building one imports JAX)."""
        if self._fn is None:
            self._fn = self._build()
        return self._fn

    def __call__(self, *args):
        call, out = self._lite_run(args)
        return out if call is not None else self._jax_call(args)(*args)

    def _jax_call(self, args):
        """JAX's executable for ``args``: from memory, from disk, or compiled."""
        sig = signature(args)
        call = self._calls.get(sig)
        if call is None:
            with self._lock:
                call = self._calls.get(sig)
                if call is None:
                    call = self._calls[sig] = self._load_or_compile(sig, args)
        if not callable(call):  # a future from prepare()
            call = self._calls[sig] = call.result()
        return call

    # --- without JAX: entries of brdffit.xrt beside the executables, for a process that has not imported it ---
    def _lite_path(self, sig) -> str | None:
        root = folder() if self.enabled else None
        if root is None:
            return None
        key = hashlib.sha256(repr(("xrt", self.name, sig, runtime_key())).encode()).hexdigest()[:40]
        return os.path.join(root, key + ".xrt")

    def _lite_call(self, args):
        sig = xrt.signature(args)
        call = self._lite.get(sig, False)
        if call is False:
            path = self._lite_path(sig)
            call = self._lite[sig] = xrt.load(path) if path is not None and os.path.exists(path) else None
        elif call is not None and not callable(call):  # a future from prepare()
            call = self._lite[sig] = call.result()
        return call

    def _lite_bad(self, args) -> bool:
        """Whether this process found an xrt entry for ``args`` that it could not load."""
        if not self._lite:
            return False
        sig = xrt.signature(args)
        path = self._lite_path(sig)
        return path is not None and self._lite.get(sig, False) is None and os.path.exists(path)

    def _write_lite(self, compiled, args) -> None:
        """Write the xrt entry of a freshly compiled executable (a loaded one, serialized again, would lack its
        machine code: measured, XLA then fails on a missing function)."""
        path = self._lite_path(xrt.signature(args))
        blob = xrt.entry(compiled, args) if path is not None else None
        if blob is not None:
            from .atomic import write_bytes

            try:
                write_bytes(path, blob)
            except OSError:  # a read-only cache: JAX serves later runs
                pass

    def _lite_run(self, args):
        """brdffit.xrt's executable for ``args`` and its result, where JAX is not imported and one is on disk;
        (None, None) where it cannot serve them (the caller goes to JAX)."""
        if xrt.wanted() and self.enabled:
            call = self._lite_call(args)
            if call is not None:
                try:
                    return call, call(*args)
                except Exception:  # noqa: BLE001 - arguments it does not take, a runtime that fails: JAX's turn
                    self._lite[xrt.signature(args)] = None
        return None, None

    def lite(self, *args):
        """brdffit.xrt's executable for arguments shaped like ``args``, tried once on ``args``, or None (the
        caller goes to :meth:`resolve`)."""
        return self._lite_run(args)[0]

    def resolve(self, *args):
        """The executable for arguments shaped like ``args``: a caller in a tight loop (MCMC's thousands of
        calls) skips the signature lookup of each call (measured 65 us a call)."""
        return self._jax_call(args)

    def prepare_once(self, key, make_args) -> None:
        """:meth:`prepare` of ``make_args()`` unless already asked for ``key`` (the caller's hashable name for
        the arguments' shapes): making them and their signature, every warm fit, measured 0.1 ms of 4.8.  A
        build (:func:`building`) prepares every time: each build reports each module."""
        if key not in self._prepared or exporting():
            self._prepared.add(key)
            self.prepare(*make_args())

    def prepare(self, *args) -> None:
        """Start getting the executable for arguments shaped like ``args`` ready, in the background."""
        if xrt.wanted() and self.enabled and not exporting():
            sig = xrt.signature(args)
            if sig in self._lite:
                return
            path = self._lite_path(sig)
            if path is not None and os.path.exists(path):
                self._lite[sig] = _pool().submit(xrt.load, path)
                return
        sig = signature(args)
        # a build exports every function it is asked for, whatever this process has compiled already (a test
        # process that had fitted the same shapes reported nothing for them)
        if sig not in self._calls or exporting():
            shaped = jax.tree_util.tree_map(
                lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=getattr(a, "weak_type", False))
                if hasattr(a, "shape") else a, args)
            if exporting():
                self._export(shaped)
                return
            path = self._path(sig)
            if path is not None and os.path.exists(path):
                self._calls[sig] = _pool().submit(self._load_or_compile, sig, shaped, True)
            else:  # trace and lower here (Python: the GIL), compile there (XLA: two at a time)
                lowered = self._lower(shaped)
                self._calls[sig] = _pool().submit(self._compile_for, lowered, path, shaped)

    # --- exported modules: a first run lowers the module built at install instead of tracing the function ---
    def _export_path(self, args) -> str | None:
        if not self.poly or not self.enabled:
            return None
        sig = []
        for i, a in enumerate(args):
            leaves, tree = jax.tree_util.tree_flatten(a)
            shapes = [tuple(getattr(x, "shape", ())) for x in leaves]
            dtypes = [str(getattr(x, "dtype", type(x).__name__)) for x in leaves]
            sig.append((str(tree), tuple((_with_axis(sh, self.poly[i], "*") if i in self.poly and sh else sh, dt)
                                         for sh, dt in zip(shapes, dtypes))))
        key = hashlib.sha256(repr((self.name, tuple(sig), export_key())).encode()).hexdigest()[:40]
        return os.path.join(EXPORTS, key + ".stablehlo")

    def _lower(self, args):
        """``self.fn`` lowered for ``args`` (arrays or shapes): from its exported module where one was built
        for this brdffit and jax (tracing skipped: 0.3-1 s a function), else traced."""
        path = self._export_path(args)
        if path is not None and os.path.exists(path):
            try:
                from jax import export

                _export_ready()
                with open(path, "rb") as f:
                    exported = export.deserialize(bytearray(f.read()))
                return jax.jit(exported.call).lower(*args)
            except Exception:  # noqa: BLE001 - stale, truncated or not matching: traced as usual
                pass
        return self.fn.lower(*args)

    def _export(self, shaped) -> None:
        """Trace with symbolic leading axes for the ``poly`` arguments and write the module (build mode)."""
        path = self._export_path(shaped)
        if path is None:
            return
        file = os.path.basename(path)
        if os.path.exists(path):
            _BUILT.append((self.name, "current", file))
            return
        from jax import export

        from .atomic import write_bytes

        _export_ready()
        dims = dict(zip(self.poly, export.symbolic_shape(", ".join(f"a{i}" for i in self.poly))))  # one scope
        args = []
        for i, a in enumerate(shaped):
            if i in dims:
                a = jax.tree_util.tree_map(
                    lambda x, n=dims[i], ax=self.poly[i]: jax.ShapeDtypeStruct(_with_axis(x.shape, ax, n), x.dtype)
                    if getattr(x, "shape", ()) else x, a)
            args.append(a)
        try:
            blob = export.export(self.fn, platforms=["cpu"])(*args).serialize()
        except Exception as e:  # noqa: BLE001 - a function that needs concrete sizes: first runs trace it
            _BUILT.append((self.name, f"not exported: {type(e).__name__}", file))
            return
        os.makedirs(EXPORTS, exist_ok=True)
        write_bytes(path, bytes(blob))
        _BUILT.append((self.name, "exported", file))

    def _path(self, sig) -> str | None:
        root = folder() if self.enabled else None
        if root is None:
            return None
        key = hashlib.sha256(repr((self.name, str(sig[0]), sig[1], runtime_key())).encode()).hexdigest()[:40]
        return os.path.join(root, key + ".bin")

    def _load_or_compile(self, sig, args, ahead: bool = False):
        path = self._path(sig)
        if path is None:
            return self._lower(args).compile(self._xla_options())
        from jax.experimental import serialize_executable as se

        if self._lite_bad(args):  # its xrt entry is corrupt: compiled again to write both (a loaded executable,
            return self._compile_for(self._lower(args), path, args)  # serialized again, lacks its machine code)
        try:
            with open(path, "rb") as f:
                payload, in_tree, out_tree, lapack = pickle.loads(f.read())
            if lapack:  # its LAPACK kernels are registered when lowering would have run: do it now
                from jax._src.lax import linalg

                linalg.initialize_lapack()
            loaded = se.deserialize_and_load(payload, in_tree, out_tree)
            _touch(os.path.dirname(path))
            return loaded
        except FileNotFoundError:
            pass
        except Exception:  # noqa: BLE001 - truncated, corrupt, or from another build: replaced below
            pass
        return self._compile_for(self._lower(args), path, args)

    def _xla_options(self) -> dict | None:
        cpu = jax.default_backend() == "cpu"
        return {k: v for k, v in self.options.items() if cpu or not k.startswith("xla_cpu_")} or None

    def _compile_for(self, lowered, path, args):
        """Compile, and keep the executable at ``path`` (None: nowhere) and its entry for brdffit.xrt beside it."""
        compiled = lowered.compile(self._xla_options())
        if path is not None:
            try:
                from jax.experimental import serialize_executable as se

                from .atomic import write_bytes

                os.makedirs(os.path.dirname(path), exist_ok=True)
                lapack = "lapack" in compiled.as_text()
                write_bytes(path, pickle.dumps((*se.serialize(compiled), lapack), protocol=pickle.HIGHEST_PROTOCOL))
                _touch(os.path.dirname(path))
                if not lapack:
                    self._write_lite(compiled, args)
            except Exception:  # noqa: BLE001 - a read-only folder or an executable that cannot serialize: no cache
                pass
        return compiled


def jit(name: str, static_argnames=(), enabled=lambda static: True):
    """``functools.partial(jax.jit, static_argnames=...)`` with executables kept on disk.

    Each combination of static arguments is its own :class:`cached` function,
    named by ``name`` and the static values (a model by its name); ``enabled``
    (static dict -> bool) says which combinations may be cached by name
    (e.g. only built-in models).  Dynamic arguments are positional.
    """
    def wrap(fn):
        table: dict = {}

        @functools.wraps(fn)
        def call(*args, **static):
            key = tuple(sorted((k, _static_key(v)) for k, v in static.items()))
            c = table.get(key)
            if c is None:
                c = table[key] = cached(f"{name}/{key}", build=lambda: jax.jit(functools.partial(fn, **static)),
                                        enabled=enabled(static))
            return c(*args)

        call.cache_clear = table.clear
        return call

    return wrap


def _static_key(v):
    name = getattr(v, "name", None)
    return f"model:{name}" if name is not None and hasattr(v, "params") else repr(v)
