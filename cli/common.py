"""What every subcommand checks before it works: output paths, sizes of memory; and how warnings print."""

from __future__ import annotations

import os


def output_file(path: str | None, suffixes: tuple[str, ...], flag: str, required: bool = True) -> str | None:
    """Check an output file before any work: named, ending right, in a folder that exists and can be written."""
    from brdffit.errors import BrdfError

    if path is None:
        if required:
            raise BrdfError(f"{flag} FILE is required")
        return None
    if not path.strip():
        raise BrdfError(f"{flag} '': an empty file name")
    if suffixes and not path.lower().endswith(suffixes):
        raise BrdfError(f"{flag} '{path}': the file name must end in {' or '.join(suffixes)}")
    if os.path.isdir(path):
        raise BrdfError(f"{flag} '{path}': is a folder, not a file")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise BrdfError(f"{flag} '{path}': the folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise BrdfError(f"{flag} '{path}': the folder {folder} cannot be written")
    from brdffit.atomic import check_output, special

    try:
        check_output(path)
    except BrdfError as e:
        raise BrdfError(f"{flag} {e}") from None
    if special(path) is None:
        can_hold(folder, f"{flag} '{path}'")
    return path


def can_hold(folder: str, what: str) -> None:
    """Whether ``folder`` can hold a new file, tried with one (an access check says yes to root on a read-only
    file system, and to a full disk)."""
    import tempfile

    from brdffit.errors import BrdfError

    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".brdffit-probe.")
    except OSError as e:
        raise BrdfError(f"{what}: the folder {folder} cannot hold a new file ({e.strerror})") from None
    os.close(fd)
    os.unlink(probe)


def output_folder(path: str | None, flag: str) -> str:
    """Check an output folder before any work: named, a folder (or creatable), writable."""
    from brdffit.errors import BrdfError

    if path is None or not path.strip():
        raise BrdfError(f"{flag} FOLDER is required" if path is None else f"{flag} '': an empty folder name")
    if os.path.exists(path) and not os.path.isdir(path):
        raise BrdfError(f"{flag} '{path}': exists and is not a folder")
    parent = path if os.path.isdir(path) else os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise BrdfError(f"{flag} '{path}': the folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise BrdfError(f"{flag} '{path}': {parent} cannot be written")
    return path


def show_warnings(command: str) -> None:
    """Library warnings as one line each (``brdffit fit: warning: ...``), without source paths and code."""
    import sys
    import warnings

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"brdffit {command}: warning: {' '.join(str(message).split())}", file=file or sys.stderr)

    warnings.showwarning = show
