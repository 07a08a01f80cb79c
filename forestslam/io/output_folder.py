"""An output folder is whole or absent.

A run writes into a hidden staging folder beside its output folder and renames it into place only when
every file is written; a run that fails or is interrupted removes it. So the output folder is either
as it was before the run (absent, or the previous run's, complete) or the new run's, complete; never a
mixture. ``overwrite`` replaces the previous folder as a whole: no file of an earlier run survives.

The staging folder lies in the output's parent (or, when that does not exist yet, in its nearest
existing ancestor), so the final step is a rename within one file system. Missing parents are
created only then: a failed run leaves no new folder behind.
"""

from __future__ import annotations

import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from ..errors import OutputError

STAGING_TAG = ".forestslam-staging-"
REPLACED_TAG = ".forestslam-replaced-"


def check_output_target(path: str | Path, *, overwrite: bool, inputs: tuple[str | Path, ...] = ()) -> Path:
    """The output folder ``path`` as a run may write it: refused (OutputError) when it is a file, a
    non-empty folder without ``overwrite``, or a folder holding one of the ``inputs`` (replacing it
    would delete the input)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"output {path} exists and is not a folder")
    blocking = next((a for a in path.absolute().parents if a.exists()), None)
    if blocking is not None and not blocking.is_dir():
        raise OutputError(f"cannot create output folder {path}: {blocking} is a file, not a folder")
    for p in inputs:
        if Path(p).resolve().is_relative_to(path.resolve()):
            raise OutputError(f"output folder {path} holds the input {Path(p).name}; choose another output folder")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise OutputError(
            f"output folder {path} is not empty; pass --overwrite (overwrite=True in Python) to replace it as a whole"
        )
    return path


def _existing_ancestor(path: Path) -> Path:
    here = path.absolute().parent
    while not here.is_dir():
        here = here.parent
    return here


@contextmanager
def whole_or_absent(path: str | Path, *, overwrite: bool, inputs: tuple[str | Path, ...] = ()) -> Iterator[Path]:
    """Yield an empty staging folder to write the outputs into; when the block completes, it becomes
    ``path`` (replacing the previous folder when ``overwrite``); when the block raises (an error, Ctrl-C,
    SystemExit), it is removed and ``path`` is left as it was.

    Refuses what :func:`check_output_target` refuses, before anything is written.
    """
    path = check_output_target(path, overwrite=overwrite, inputs=inputs)
    home = _existing_ancestor(path)
    _remove_abandoned(home, path.name)
    try:
        staging = Path(home / f".{path.name}{STAGING_TAG}{os.getpid()}")
        if staging.exists():  # left by a run of this same process id that was killed outright
            shutil.rmtree(staging)
        staging.mkdir()
    except OSError as exc:
        raise OutputError(
            f"cannot write into {home}: {exc.strerror or exc}; choose an output folder you can write to"
        ) from None
    try:
        yield staging
        _put_in_place(staging, path)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def _remove_abandoned(home: Path, name: str) -> None:
    """Staging folders of this output left by runs killed outright (SIGKILL, a worker stopped with its
    cluster) on this machine: their process is gone, so they can never be finished."""
    for old in home.glob(f".{name}{STAGING_TAG}*"):
        try:
            pid = int(old.name.rsplit("-", 1)[1])
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(old, ignore_errors=True)
        except (ValueError, PermissionError, OSError):  # not ours to judge: another user's, or no pid
            continue


def _put_in_place(staging: Path, path: Path) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.is_dir():
            replaced = path.parent / f".{path.name}{REPLACED_TAG}{os.getpid()}"
            if replaced.exists():
                shutil.rmtree(replaced)
            os.rename(path, replaced)
            os.rename(staging, path)
            shutil.rmtree(replaced, ignore_errors=True)
        else:
            os.rename(staging, path)
    except OSError as exc:
        raise OutputError(f"cannot move the finished outputs into {path}: {exc.strerror or exc}") from None
