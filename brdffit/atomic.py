"""Atomic output files: a reader never sees half a file, a failed write leaves nothing.

Every writer in brdffit (CSV, MERL, JSON, PNG, EXR) writes to a temporary file
in the destination folder and renames it over the destination with
``os.replace``, which is atomic on POSIX and Windows when both lie on one file
system.  On any error, Ctrl-C and (through the CLI's handler) SIGTERM, the
temporary file is removed and the destination is left as it was.  A SIGKILL
cannot be handled: its temporary file (hidden, named after the writing
process) is removed by the next write to the same destination once that
process is gone.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from pathlib import Path
from typing import Iterator

from .errors import BrdfError, OptionError

_UMASK = os.umask(0)
os.umask(_UMASK)


_KINDS = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISSOCK, "a socket"), (stat.S_ISDIR, "a folder"))


def special(path: str | os.PathLike) -> str | None:
    """What ``path`` is where it exists and is not a regular file ("a FIFO", "a character device", ...), after
    symlinks; None for a regular file or nothing."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return None
    return next((name for test, name in _KINDS if test(mode)), None)


def check_input(path: str | os.PathLike, what: str = "a file", error: type = BrdfError, folders: bool = False) -> None:
    """Refuse, before opening it, an input that is not a regular file (``what``: "a sample file"): reading a
    FIFO would wait forever for a writer, a device would never end.  ``folders`` leaves a folder to the caller's
    own message; ``error`` is the exception raised."""
    kind = special(path)
    if kind is not None and not (folders and kind == "a folder"):
        raise error(f"{os.fspath(path)}: is {kind}, not {what}")


def _device(path: Path) -> bool:
    return special(path) in ("a character device", "a block device")


def check_output(path: str | os.PathLike) -> None:
    """Refuse an output that exists as something no file may replace (a FIFO, a socket, a folder).  A device
    (``/dev/null``) is written through, not replaced."""
    kind = special(path)
    if kind is not None and kind not in ("a character device", "a block device"):
        raise BrdfError(f"{os.fspath(path)}: is {kind}: no file is written over it")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed to ``path``.

    For libraries that want a file name rather than a file object (Pillow,
    OpenEXR).  The temporary name ends with the destination's suffix, so that a
    writer choosing its format by extension chooses the right one.
    """
    with atomic_paths(path) as (tmp,):
        yield tmp


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def _remove_stale(path: Path) -> None:
    """Remove temporary files of ``path`` left by writers that were killed (their process is gone)."""
    prefix = f".{path.name}."
    try:
        names = [n for n in os.listdir(path.parent or ".") if n.startswith(prefix) and ".tmp" in n]
    except OSError:
        return
    for n in names:
        pid = n[len(prefix):].split(".", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not _alive(int(pid)):
            with contextlib.suppress(OSError):
                os.unlink(os.path.join(path.parent, n))


@contextlib.contextmanager
def atomic_paths(*paths: str | os.PathLike) -> Iterator[list[Path]]:
    """:func:`atomic_path` for files that belong together (a data file and its sidecar): all or none.

    Each is written to its temporary path; only when every one is written are
    they renamed, and a rename that fails removes the files renamed before it,
    so that no file is left without its partner.
    """
    with contextlib.ExitStack() as stack:
        temps = [stack.enter_context(_staged(Path(p))) for p in paths]
        yield temps
        done: list[Path] = []
        try:
            for tmp, path in zip(temps, paths):
                if tmp != Path(path):  # a device is written through, not replaced
                    os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the file the usual permissions
                    os.replace(tmp, path)
                    done.append(Path(path))
        except BaseException:
            for path in done:
                with contextlib.suppress(OSError):
                    path.unlink()
            raise


@contextlib.contextmanager
def _staged(path: Path) -> Iterator[Path]:
    """A temporary path beside ``path``, removed on the way out unless it was renamed (:func:`atomic_paths`)."""
    check_output(path)
    if _device(path):
        yield path
        return
    _remove_stale(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp" + path.suffix)
    os.close(fd)
    try:
        yield Path(tmp)
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w", encoding: str | None = "utf-8", newline: str | None = "\n"):
    """Open a temporary file beside ``path`` for writing; rename it to ``path`` on success.

    ``mode`` is ``"w"`` (text, UTF-8, ``\\n`` line ends) or ``"wb"``.  The data
    is flushed and synced to disk before the rename.
    """
    if mode not in ("w", "wb"):
        raise OptionError("mode", f"atomic_write: {{option}} must be 'w' or 'wb', not {mode!r}")
    kw = {} if "b" in mode else {"encoding": encoding, "newline": newline}
    with atomic_path(path) as tmp:
        with open(tmp, mode, **kw) as f:
            yield f
            f.flush()
            if not _device(tmp):  # a device (/dev/null) cannot be synced, and need not be
                os.fsync(f.fileno())


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_write(path, "wb") as f:
        f.write(data)


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically (UTF-8, ``\\n`` line ends)."""
    with atomic_write(path, "w") as f:
        f.write(text)
