"""Outputs appear complete or not at all: write to a temporary name beside the target, rename when done."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

from ..errors import OutputError


def same_file(a: str | Path, b: str | Path) -> bool:
    """True when both paths name one existing file (also through links)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


@contextlib.contextmanager
def atomic_output(path: str | Path, *, protect: tuple[str | Path, ...] = ()) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; on success rename it to ``path``.

    On any exception (including KeyboardInterrupt) the temporary file is removed and ``path`` is left
    as it was. ``protect`` lists input files the output must never replace.
    """
    path = Path(path)
    for p in protect:
        if same_file(path, p) or Path(path).resolve() == Path(p).resolve():
            raise OutputError(f"refusing to write {path}: it is the input file {p}; choose another output")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise OutputError(f"output folder {folder} does not exist")
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=folder)
    except OSError as exc:
        raise OutputError(f"cannot write into {folder}: {exc.strerror}") from None
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        # mkstemp makes the file private; give it the permissions any new file would get.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OutputError(f"writing {path} failed: {exc.strerror or exc}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text(path: str | Path, text: str, *, protect: tuple[str | Path, ...] = ()) -> None:
    """Write a small text file (UTF-8) atomically."""
    with atomic_output(path, protect=protect) as tmp:
        tmp.write_text(text, encoding="utf-8")
