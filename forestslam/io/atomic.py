"""Outputs appear complete or not at all: write to a temporary name beside the target, rename when done.

The temporary file is ``.<name>.<random>.partial`` in the target's folder (the same file system, so the
final :func:`os.replace` is atomic). Any failure or interrupt removes it; a full disk, a read-only or
forbidden folder become an :class:`~forestslam.errors.OutputError` that says so and what to do.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from ..errors import OutputError

PARTIAL_SUFFIX = ".partial"

_NO_SPACE = (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC), errno.EFBIG)
_FORBIDDEN = (errno.EACCES, errno.EPERM, errno.EROFS)


def same_file(a: str | Path, b: str | Path) -> bool:
    """True when both paths name one existing file (also through links)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def write_failure_message(path: str | Path, exc: BaseException) -> str:
    """One sentence on why writing ``path`` failed and what to do, from the OSError ``exc``.

    >>> import errno
    >>> write_failure_message("out/corrected.laz", OSError(errno.ENOSPC, "No space left on device"))[:60]
    'writing out/corrected.laz failed: no space left on the devic'
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    code = getattr(exc, "errno", None)
    if code in _NO_SPACE:
        what = (
            "the file is larger than this file system or your limits allow"
            if code == errno.EFBIG
            else "no space left on the device"
        )
        return (
            f"writing {path} failed: {what} (folder {folder}); free some space or choose an output folder "
            f"on another disk, then run again (the partial file was removed)"
        )
    if code in _FORBIDDEN:
        why = "the file system is read-only" if code == errno.EROFS else "permission denied"
        return (
            f"writing {path} failed: {why} in {folder}; choose an output folder you can write to "
            f"(the partial file was removed)"
        )
    reason = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
    return f"writing {path} failed: {reason} (the partial file was removed)"


@contextlib.contextmanager
def atomic_output(path: str | Path, *, protect: tuple[str | Path, ...] = ()) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; on success rename it to ``path``.

    On any exception (including KeyboardInterrupt) the temporary file is removed and ``path`` is left
    as it was. An OSError (disk full, permission denied) becomes an :class:`OutputError` whose message
    names the file and the remedy. ``protect`` lists input files the output must never replace.
    """
    path = Path(path)
    for p in protect:
        if same_file(path, p) or Path(path).resolve() == Path(p).resolve():
            raise OutputError(f"refusing to write {path}: it is the input file {p}; choose another output")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise OutputError(f"output folder {folder} does not exist; create it or choose another output")
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=PARTIAL_SUFFIX, dir=folder)
    except OSError as exc:
        raise OutputError(_cannot_create_message(folder, exc)) from None
    tmp = Path(tmp_name)
    try:  # from here on, whatever happens (an interrupt too), the temporary file goes
        os.close(fd)
        yield tmp
        # mkstemp makes the file private; give it the permissions any new file would get.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OutputError(write_failure_message(path, exc)) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def check_output_folder(folder: str | Path, *, needed_bytes: int = 0) -> None:
    """OutputError unless a file can be created in ``folder`` and ``needed_bytes`` fit on its disk.

    Meant to run before long work, so a read-only folder or a full disk is found in a second rather than
    when the first output is written. The probe file has no name (``O_TMPFILE`` where available) and is
    gone when the check returns.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise OutputError(f"output folder {folder} does not exist; create it or choose another output")
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise OutputError(_cannot_create_message(folder, exc)) from None
    free = shutil.disk_usage(folder).free
    if needed_bytes > free:
        raise OutputError(
            f"output folder {folder} has {free / 1e6:,.0f} MB free, but the outputs need about "
            f"{needed_bytes / 1e6:,.0f} MB; free some space or choose an output folder on another disk"
        )


def _cannot_create_message(folder: Path, exc: OSError) -> str:
    if exc.errno in _NO_SPACE:
        return f"cannot write into {folder}: no space left on the device; free some space or choose another folder"
    if exc.errno in _FORBIDDEN:
        why = "the file system is read-only" if exc.errno == errno.EROFS else "permission denied"
        return f"cannot write into {folder}: {why}; choose an output folder you can write to"
    return f"cannot write into {folder}: {exc.strerror or exc}"


def write_text(path: str | Path, text: str, *, protect: tuple[str | Path, ...] = ()) -> None:
    """Write a small text file (UTF-8) atomically."""
    with atomic_output(path, protect=protect) as tmp:
        tmp.write_text(text, encoding="utf-8")
