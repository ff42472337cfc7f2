"""Compiled functions that persist between processes, through JAX's public APIs alone.

A fit calls three to six compiled functions (the search's scan, the solve, the
uncertainty summary).  Preparing them, not computing with them, is most of a
one-shot ``brdffit fit``: tracing a solver takes 0.3-1 s, compiling it 0.5-1.7 s.
Two caches on disk, both in brdffit's cache folder, remove that work from
every process after the first:

*Executables*: JAX's persistent compilation cache
    (``jax_compilation_cache_dir``), set to ``CACHE/xla`` when brdffit is
    imported, unless the program has set a folder of its own.  Entries are
    XLA's serialized executables keyed by JAX on the lowered module, the
    compile options, the device and the JAX version; brdffit bounds the folder
    to :data:`MAX_XLA_BYTES` (least recently used entries go), which also
    makes JAX lock the folder while it reads or writes an entry, so that
    processes sharing it never read half an entry.

*Exported modules*: the StableHLO of the built-in models' functions
    (:mod:`jax.export`, a flatbuffer), with the sample and start counts
    symbolic, written to ``CACHE/exported/BUILD`` the first time a function is
    prepared.  A later process lowers the stored module instead of tracing the
    Python function (tracing is most of a first run), for any number of
    samples.  ``BUILD`` is a hash of the jax and jaxlib versions, float64 mode
    and brdffit's own source, so that a module never outlives the code it was
    made from; the folders of all but the :data:`KEEP` builds used last are
    removed.  A module that cannot be read is made again, quietly.

Both hold code that runs in the user's process, so both are used only in a
folder that is the user's own: owned by the user and writable by nobody else
(:func:`trusted`).  Any other folder (a shared scratch disk, a group folder) is
not read at all, with one warning.  The cache folder is ``BRDFFIT_CACHE_DIR``,
else ``$XDG_CACHE_HOME/brdffit`` (``~/.cache/brdffit``), created with mode
0700; ``BRDFFIT_NO_CACHE=1`` turns both caches off.  Nothing in it is ever
unpickled.

XLA options: :data:`COMPILE_OPTIONS` are passed to every CPU compile; an
option that the installed XLA does not know (a retired flag) is dropped with
one warning, and the fit goes on without it.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import shutil
import stat
import threading
import warnings
from pathlib import Path

import jax

from . import _cache_root


class CacheWarning(UserWarning):
    """The cache folder is not used (not the user's own), or an XLA option was dropped."""


#: bytes of executables kept in ``CACHE/xla`` at most (JAX evicts the least recently used beyond it)
MAX_XLA_BYTES = 2 << 30
#: build folders of exported modules kept: this build's and the three used most recently
KEEP = 4


def trusted(path: str) -> bool:
    """Whether ``path`` is a folder of the user's own: owned by this user and writable by nobody else.

    Code from any other folder could be anyone's: an executable or a module
    found there would run in this process.
    """
    try:
        st = os.stat(path)
    except OSError:
        return False
    return stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid() and not st.st_mode & (stat.S_IWGRP | stat.S_IWOTH)


_WARNED: set = set()


def _warn_once(key: str, message: str) -> None:
    if key not in _WARNED:
        _WARNED.add(key)
        warnings.warn(message, CacheWarning, stacklevel=3)


def _own_folder(path: str, warn: bool = True) -> str | None:
    """``path``, made (mode 0700) where missing, if it is the user's own (:func:`trusted`); None, with one
    warning (``warn``), where it is not; None quietly where it cannot be made (a read-only home: every run
    compiles)."""
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
    except OSError:
        return None
    if trusted(path):
        return path
    if not warn:
        return None
    try:
        st = os.stat(path)
        why = "not yours" if st.st_uid != os.getuid() else f"writable by others (mode {stat.S_IMODE(st.st_mode):o})"
    except OSError:
        why = "not readable"
    _warn_once(path, f"the cache folder {path} is {why}: it is not used, since compiled code found there would "
                     f"run in this process (chmod go-w it, or set BRDFFIT_CACHE_DIR to a folder of your own)")
    return None


def folder(warn: bool = True) -> str | None:
    """brdffit's cache folder if it may be used (:func:`trusted`), else None (with one warning: ``warn``)."""
    root = _cache_root()
    return None if root is None else _own_folder(root, warn)


def configure() -> None:
    """Point JAX's persistent compilation cache at ``CACHE/xla`` (called once, when brdffit is imported).

    A folder the program chose itself (``jax_compilation_cache_dir`` set before
    brdffit was imported, or ``JAX_COMPILATION_CACHE_DIR``) is left as it is.
    Every executable is kept, however quick its compile (JAX's default keeps
    only those over a second), in at most :data:`MAX_XLA_BYTES`.
    """
    if jax.config.jax_compilation_cache_dir:
        return
    # quietly here: a folder that is not the user's own is warned about when brdffit first compiles, where the
    # program (the CLI) shows warnings its own way
    root = folder(warn=False)
    xla = None if root is None else _own_folder(os.path.join(root, "xla"), warn=False)
    if xla is None:
        return
    jax.config.update("jax_compilation_cache_dir", xla)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    jax.config.update("jax_compilation_cache_max_size", MAX_XLA_BYTES)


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


@functools.lru_cache(maxsize=1)
def export_key() -> str:
    """What an exported module depends on: the jax and jaxlib versions, float64 mode and brdffit's source."""
    from importlib.metadata import version

    return _digest(jax.__version__, version("jaxlib"), str(jax.config.jax_enable_x64))


def exports_folder() -> str | None:
    """This build's folder of exported modules, if brdffit's cache folder may be used."""
    root = os.environ.get("BRDFFIT_EXPORTS")
    root = root or (None if folder() is None else os.path.join(folder(), "exported"))
    root = None if root is None else _own_folder(root)
    return None if root is None else _own_folder(os.path.join(root, export_key()[:16]))


_TOUCHED: set = set()


def _touch(current: str) -> None:
    """Mark this build's folder of modules used (its mtime) once per process, and remove the folders of all but
    the KEEP - 1 other builds used last: every brdffit and jax build exports its own."""
    if current in _TOUCHED:
        return
    _TOUCHED.add(current)
    try:
        os.utime(current)
        parent = os.path.dirname(current)
        others = [e for e in os.scandir(parent) if e.path != current and e.is_dir(follow_symlinks=False)]
        for e in sorted(others, key=lambda e: e.stat().st_mtime, reverse=True)[KEEP - 1:]:
            shutil.rmtree(e.path, ignore_errors=True)
    except OSError:
        pass


#: while :func:`building` runs: (function name, outcome, module file name) of each function prepared
_BUILT: list | None = None


@contextlib.contextmanager
def building():
    """Build mode (:mod:`brdffit.prebuild`): :meth:`cached.prepare` exports its function instead of compiling
    it.  Yields the list of (function name, outcome, module file name) it fills."""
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


_POOL = None


def _pool():
    """Two threads: XLA compiles and loads executables outside the GIL, so two run at once on two cores."""
    global _POOL
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(max_workers=2, thread_name_prefix="brdffit-compile")
    return _POOL


#: XLA options every CPU compile of brdffit's gets, beside a function's own: the CPU backend's older loop
#: emitters instead of its MLIR fusion emitters, which compiled a default fit's functions about twice as slowly
#: here for the same run time (``benchmarks/cold_start.py``).  One that XLA does not know is dropped
#: (:func:`compile_with`).
COMPILE_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
_REFUSED: set = set()  # options the installed XLA refused


def compile_with(lowered, options: dict | None):
    """``lowered.compile(options)``; where XLA refuses the options (one it does not know), compiled without
    the refused ones, with one warning, and those are not passed again."""
    options = {k: v for k, v in (options or {}).items() if k not in _REFUSED}
    if not options:
        return lowered.compile()
    try:
        return lowered.compile(options)
    except Exception as e:  # noqa: BLE001 - retried below; a failure without the options is raised from there
        error = e
    kept = {}
    for k, v in options.items():  # find the ones XLA refuses (a compile of nothing would not tell)
        try:
            lowered.compile({**kept, k: v})
            kept[k] = v
        except Exception:  # noqa: BLE001
            _REFUSED.add(k)
    if not _REFUSED & set(options):
        raise error
    _warn_once(f"xla:{sorted(_REFUSED)}", f"XLA does not take the compile option(s) {', '.join(sorted(_REFUSED))} "
                                          f"({' '.join(str(error).split())[:200]}): compiling without them")
    return lowered.compile(kept or None)


def signature(args) -> tuple:
    """The argument signature an executable is specialised on (hashable, cheap)."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    return tree, tuple((getattr(a, "shape", ()), a.dtype if hasattr(a, "dtype") else type(a).__name__,
                        bool(getattr(a, "weak_type", False))) for a in leaves)


def _with_axis(shape, axis: int, size) -> tuple:
    """``shape`` with its ``axis`` replaced by ``size`` (a symbol, or "*" in a key)."""
    shape = list(shape)
    shape[axis] = size
    return tuple(shape)


def _shaped(args):
    return jax.tree_util.tree_map(
        lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=getattr(a, "weak_type", False))
        if hasattr(a, "shape") else a, args)


class cached:
    """A jitted function compiled once per argument signature, its executables and modules kept on disk.

    Call it with positional arguments (pytrees of arrays).  :meth:`prepare`
    starts compiling (or loading) the executable for some arguments in the
    background, so that a command can get several ready at once (a first fit's
    compilations overlap on two cores).  ``enabled=False`` (a user's own model)
    exports nothing.  ``options`` are XLA options for this function alone.
    ``poly`` are the positions of the arguments whose leading axis (samples,
    starts) may be any size, or (position, axis) for another axis: their
    exported module serves every size.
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
        self._lock = threading.Lock()  # threads calling one new signature at once (a batch's halves) compile it once
        self._prepared: set = set()  # keys of prepare_once

    @property
    def fn(self):
        """The jitted function (built on first use)."""
        if self._fn is None:
            self._fn = self._build()
        return self._fn

    def __call__(self, *args):
        return self.resolve(*args)(*args)

    def resolve(self, *args):
        """The executable for arguments shaped like ``args``: a caller in a tight loop (MCMC's thousands of
        calls) skips the signature lookup of each call (measured 65 us a call)."""
        sig = signature(args)
        call = self._calls.get(sig)
        if call is None:
            with self._lock:
                call = self._calls.get(sig)
                if call is None:
                    call = self._calls[sig] = self._compile(self._lower(_shaped(args)))
        if not callable(call):  # a future from prepare()
            call = self._calls[sig] = call.result()
        return call

    def prepare_once(self, key, make_args) -> None:
        """:meth:`prepare` of ``make_args()`` unless already asked for ``key`` (the caller's hashable name for
        the arguments' shapes).  A build (:func:`building`) prepares every time: each build reports each module."""
        if key not in self._prepared or exporting():
            self._prepared.add(key)
            self.prepare(*make_args())

    def _compile(self, lowered):
        cpu = jax.default_backend() == "cpu"
        return compile_with(lowered, {k: v for k, v in self.options.items() if cpu or not k.startswith("xla_cpu_")})

    def prepare(self, *args) -> None:
        """Start getting the executable for arguments shaped like ``args`` ready, in the background: lowered
        here (Python holds the GIL), compiled or loaded there (XLA: two at a time)."""
        sig = signature(args)
        if exporting():
            self._export(_shaped(args), report=True)
        elif sig not in self._calls:
            self._calls[sig] = _pool().submit(self._compile, self._lower(_shaped(args)))

    # --- exported modules: a later process lowers the stored module instead of tracing the function ---
    def _export_path(self, args) -> str | None:
        root = exports_folder() if self.poly and self.enabled else None
        if root is None:
            return None
        sig = []
        for i, a in enumerate(args):
            leaves, tree = jax.tree_util.tree_flatten(a)
            shapes = [tuple(getattr(x, "shape", ())) for x in leaves]
            dtypes = [str(getattr(x, "dtype", type(x).__name__)) for x in leaves]
            sig.append((str(tree), tuple((_with_axis(sh, self.poly[i], "*") if i in self.poly and sh else sh, dt)
                                         for sh, dt in zip(shapes, dtypes))))
        key = hashlib.sha256(repr((self.name, tuple(sig))).encode()).hexdigest()[:40]
        return os.path.join(root, key + ".stablehlo")

    def _lower(self, args):
        """``self.fn`` lowered for ``args`` (shapes): from its exported module, made first where it is missing
        (its symbolic trace replaces the concrete one), or traced where the function cannot be exported."""
        folder()  # warns, once, where the cache folder is not the user's own
        exported = self._export(args)
        if exported is not None:
            return jax.jit(exported.call).lower(*args)
        return self.fn.lower(*args)

    def _export(self, shaped, report: bool = False):
        """The exported module of this function for arguments shaped like ``shaped``: read from its file, else
        traced with symbolic axes and written; None where there is no folder or it cannot be exported."""
        from jax import export

        from .atomic import write_bytes

        path = self._export_path(shaped)
        if path is None:
            return None
        _touch(os.path.dirname(path))
        file = os.path.basename(path)
        if os.path.exists(path + ".none"):  # a function that needs concrete sizes: traced at every first use
            return None
        try:
            with open(path, "rb") as f:
                exported = export.deserialize(bytearray(f.read()))
            if report:
                _BUILT.append((self.name, "current", file))
            return exported
        except FileNotFoundError:
            pass
        except Exception:  # noqa: BLE001 - truncated or of another format: made again below
            pass
        dims = dict(zip(self.poly, export.symbolic_shape(", ".join(f"a{i}" for i in self.poly))))  # one scope
        args = []
        for i, a in enumerate(shaped):
            if i in dims:
                a = jax.tree_util.tree_map(
                    lambda x, n=dims[i], ax=self.poly[i]: jax.ShapeDtypeStruct(_with_axis(x.shape, ax, n), x.dtype)
                    if getattr(x, "shape", ()) else x, a)
            args.append(a)
        try:
            exported = export.export(self.fn, platforms=[jax.default_backend()])(*args)
            blob = exported.serialize()
        except Exception as e:  # noqa: BLE001 - a function that needs concrete sizes: traced as it is
            with contextlib.suppress(OSError):
                write_bytes(path + ".none", b"")
            if report:
                _BUILT.append((self.name, f"not exported: {type(e).__name__}", file))
            return None
        with contextlib.suppress(OSError):  # a full disk: the next process exports it again
            write_bytes(path, bytes(blob))
        if report:
            _BUILT.append((self.name, "exported", file))
        return exported


def jit(name: str, static_argnames=(), enabled=lambda static: True):
    """``functools.partial(jax.jit, static_argnames=...)`` compiled through :class:`cached`.

    Each combination of static arguments is its own :class:`cached` function,
    named by ``name`` and the static values (a model by its name); ``enabled``
    (static dict -> bool) says which combinations may be kept by name (e.g.
    only built-in models).  Dynamic arguments are positional.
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
