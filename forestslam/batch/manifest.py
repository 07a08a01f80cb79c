"""A campaign's manifest: the surveys to correct, from a CSV file or a folder of survey folders, checked."""

from __future__ import annotations

import csv
import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from ..errors import InputFormatError
from .summary import SUMMARY_FILES

logger = logging.getLogger(__name__)

MANIFEST_COLUMNS = ("name", "survey", "trajectory", "config", "reference", "control")
REQUIRED_COLUMNS = ("name", "survey", "trajectory")
SURVEY_SUFFIXES = (".las", ".laz")
TRAJECTORY_SUFFIXES = (".csv", ".txt")
# Folder manifests: the files a survey folder may hold besides the survey and its trajectory.
TRAJECTORY_NAMES = ("trajectory.csv", "trajectory.txt")
REFERENCE_NAME = "reference_stems.csv"
CONFIG_NAME = "config.toml"
CONTROL_NAME = "control_stems.csv"
# A name becomes an output folder: letters, digits, '.', '_' and '-', starting with a letter or digit.
_SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}")


@dataclass(frozen=True)
class BatchJob:
    """One survey of a campaign; paths are absolute (workers may run in another folder)."""

    name: str
    survey: Path
    trajectory: Path
    config_path: Path | None = None
    reference: Path | None = None
    control: Path | None = None


def read_manifest(path: str | Path) -> tuple[BatchJob, ...]:
    """Read and check a campaign manifest: a CSV file or a folder of survey folders.

    CSV: header ``name,survey,trajectory`` plus optional ``config``, ``reference`` and ``control`` columns (any
    order; blank lines and lines starting with ``#`` are skipped); relative paths are relative to the
    manifest's folder.

    Folder: every subfolder (sorted; hidden ones and earlier batch outputs skipped) is one job named after
    it. It must hold exactly one ``*.las``/``*.laz`` survey. The trajectory is ``trajectory.csv`` or
    ``trajectory.txt`` when exactly one of them is there, else the only other ``*.csv``/``*.txt`` file
    that is not ``reference_stems.csv`` or ``control_stems.csv``; anything else is an error listing the
    candidates. ``reference_stems.csv``, ``control_stems.csv`` and ``config.toml``, when there, become the
    job's reference, control stems and config.

    Every file must exist and every name must be unique (ignoring case) and a safe folder name
    (letters, digits, ``.``, ``_``, ``-``). All problems are reported at once, each naming its row.

    Raises
    ------
    InputFormatError
    """
    path = Path(path).expanduser()
    if path.is_dir():
        jobs, where = _read_manifest_folder(path)
    elif path.is_file():
        jobs, where = _read_manifest_csv(path)
    else:
        raise InputFormatError(f"manifest {path} not found: give a CSV manifest or a folder of survey folders")
    problems = check_jobs(jobs, where)
    if problems:
        shown = problems[:20] + ([f"... and {len(problems) - 20} more"] if len(problems) > 20 else [])
        raise InputFormatError(f"manifest {path} has {len(problems)} problem(s):\n  " + "\n  ".join(shown))
    return tuple(jobs)


# --- CSV manifests ------------------------------------------------------------------------------------
def _read_manifest_csv(path: Path) -> tuple[list[BatchJob], list[str]]:
    """Rows of a CSV manifest, with 'FILE line N (name)' for each, before any file check."""
    base = path.resolve().parent
    records = _csv_records(path)
    header = _csv_header(path, *records[0])
    if len(records) == 1:
        raise InputFormatError(f"manifest {path} lists no survey below its header")
    jobs, where = [], []
    for line, row in records[1:]:
        job, label = _csv_job(path, base, header, line, row)
        jobs.append(job)
        where.append(label)
    return jobs, where


def _csv_records(path: Path) -> list[tuple[int, list[str]]]:
    """(line number, stripped cells) of every row that is not blank or a ``#`` comment; at least one."""
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            records = [(i + 1, row) for i, row in enumerate(csv.reader(f))]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputFormatError(f"cannot read manifest {path}: {exc}") from None
    records = [
        (n, [c.strip() for c in row])
        for n, row in records
        if any(c.strip() for c in row) and not row[0].strip().startswith("#")
    ]
    if not records:
        raise InputFormatError(f"manifest {path} is empty; expected the header {','.join(MANIFEST_COLUMNS)}")
    return records


def _csv_header(path: Path, header_line: int, header: list[str]) -> list[str]:
    """The header's column names, lower case; known, unrepeated and with the required ones."""
    header = [h.lower() for h in header]
    unknown = [h for h in header if h not in MANIFEST_COLUMNS]
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if unknown or missing or len(set(header)) != len(header):
        raise InputFormatError(
            f"{path.name} line {header_line}: header {','.join(header)} is not "
            f"name,survey,trajectory[,config][,reference][,control]"
            + (f" (unknown: {', '.join(unknown)})" if unknown else "")
            + (f" (missing: {', '.join(missing)})" if missing else "")
        )
    return header


def _csv_job(path: Path, base: Path, header: list[str], line: int, row: list[str]) -> tuple[BatchJob, str]:
    """One row's job, paths resolved against the manifest's folder, and the row's label."""
    if len(row) != len(header):
        raise InputFormatError(
            f"{path.name} line {line}: {len(row)} fields, the header has {len(header)} ({','.join(header)})"
        )
    cell = dict(zip(header, row))
    label = f"{path.name} line {line} ({cell['name'] or 'no name'})"
    empty = [key for key in REQUIRED_COLUMNS if not cell[key]]
    if empty:
        raise InputFormatError(f"{label}: empty {', '.join(empty)} field; each row needs {', '.join(REQUIRED_COLUMNS)}")
    rel = {key: (base / Path(cell[key]).expanduser()).resolve() for key in MANIFEST_COLUMNS[1:] if cell.get(key)}
    job = BatchJob(
        cell["name"],
        rel["survey"],
        rel["trajectory"],
        rel.get("config"),
        rel.get("reference"),
        rel.get("control"),
    )
    return job, label


# --- folder manifests ---------------------------------------------------------------------------------
def _read_manifest_folder(path: Path) -> tuple[list[BatchJob], list[str]]:
    """One job per survey subfolder, by the rule in :func:`read_manifest`."""
    jobs, where, problems = [], [], []
    folders = sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith("."))
    for folder in folders:
        if any((folder / name).exists() for name in SUMMARY_FILES):
            logger.info("skipping %s: it holds the outputs of an earlier batch", folder)
            continue
        label = f"subfolder {folder.name}/"
        job, problem = _folder_job(folder, label)
        if job is None:
            problems.append(problem)
            continue
        jobs.append(job)
        where.append(label)
    if problems:
        raise InputFormatError(f"manifest folder {path} has {len(problems)} problem(s):\n  " + "\n  ".join(problems))
    if not jobs:
        raise InputFormatError(
            f"manifest folder {path} holds no survey subfolder (one *.laz/*.las and its trajectory.csv each)"
        )
    return jobs, where


def _folder_job(folder: Path, label: str) -> tuple[BatchJob | None, str]:
    """The job of one survey folder, or None and why the folder is not one."""
    files = sorted(p for p in folder.iterdir() if p.is_file())
    surveys = [p for p in files if p.suffix.lower() in SURVEY_SUFFIXES]
    if len(surveys) != 1:
        found = ", ".join(p.name for p in surveys) if surveys else "none"
        return None, (
            f"{label}: holds {len(surveys)} *.las/*.laz files ({found}); each survey folder "
            "needs exactly one (or list the surveys in a CSV manifest)"
        )
    named = [p for p in files if p.name.lower() in TRAJECTORY_NAMES]
    others = [
        p
        for p in files
        if p.suffix.lower() in TRAJECTORY_SUFFIXES and p.name.lower() not in (REFERENCE_NAME, CONTROL_NAME)
    ]
    candidates = named if named else others
    if len(candidates) != 1:
        found = ", ".join(p.name for p in candidates) if candidates else "none"
        return None, (
            f"{label}: cannot tell the trajectory ({found}); name it trajectory.csv or "
            "trajectory.txt, or list the surveys in a CSV manifest"
        )
    config = folder / CONFIG_NAME
    reference = next((p for p in files if p.name.lower() == REFERENCE_NAME), None)
    control = next((p for p in files if p.name.lower() == CONTROL_NAME), None)
    job = BatchJob(
        folder.name,
        surveys[0].resolve(),
        candidates[0].resolve(),
        config.resolve() if config.is_file() else None,
        reference.resolve() if reference else None,
        control.resolve() if control else None,
    )
    return job, ""


# --- the checks ---------------------------------------------------------------------------------------
def check_jobs(jobs: Iterable[BatchJob], where: list[str] | None = None) -> list[str]:
    """Problems with names and files, each starting with where the job came from."""
    jobs = list(jobs)
    where = where or [f"job {i + 1} ({j.name})" for i, j in enumerate(jobs)]
    problems: list[str] = []
    seen: dict[str, str] = {}
    for job, w in zip(jobs, where):
        if not _SAFE_NAME.fullmatch(job.name) or job.name.lower() in SUMMARY_FILES:
            problems.append(
                f"{w}: name {job.name!r} cannot be an output folder; use 1-100 letters, digits, "
                "'.', '_' or '-', starting with a letter or digit"
            )
        key = job.name.lower()
        if key in seen:
            problems.append(
                f"{w}: name {job.name!r} repeats {seen[key]}; names are output folders and must differ (ignoring case)"
            )
        seen.setdefault(key, w)
        problems += _file_problems(job, w)
    return problems


def _file_problems(job: BatchJob, w: str) -> list[str]:
    """The job's files that are missing, and a survey that is not LAS/LAZ."""
    problems = []
    for label, p in (
        ("survey", job.survey),
        ("trajectory", job.trajectory),
        ("config", job.config_path),
        ("reference", job.reference),
        ("control", job.control),
    ):
        if p is not None and not Path(p).is_file():
            problems.append(f"{w}: {label} {p} not found")
    if Path(job.survey).suffix.lower() not in SURVEY_SUFFIXES:
        problems.append(f"{w}: survey {Path(job.survey).name} is not a .las or .laz file")
    return problems
