"""Campaigns: correct many surveys as tasks on a Dask cluster, one output subfolder each.

manifest → jobs (validated up front) → one :func:`forestslam.pipeline.correct` per job on a Dask
worker → one small :class:`BatchRow` back per job → :class:`BatchSummary`, written as
``batch_summary.csv`` and ``batch_summary.json``. A job that fails becomes a "failed" row; the others go on.

A manifest is either

* a CSV file with the header ``name,survey,trajectory[,config][,reference][,control]`` (paths relative
  to the manifest's folder or absolute; ``config`` a TOML that replaces the batch config for that survey;
  ``reference`` a reference stem table, carried along for evaluation; ``control`` the survey's control
  stems, see ``correct --control``), or
* a folder whose subfolders each hold one survey (see :func:`read_manifest` for the rule).

>>> jobs = read_manifest("campaign/manifest.csv")                                 # doctest: +SKIP
>>> summary = run_batch(jobs, "campaign/corrected", load_config(None))            # doctest: +SKIP
>>> print(summary.to_text())                                                      # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import io
import json
import logging
import os
import re
import signal
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Collection, Iterable, Iterator

from .config import Config, load_config
from .errors import ClusterError, ForestSlamError, InputFormatError, NothingToCorrectError, OutputError

logger = logging.getLogger(__name__)

STATUS_OK = "ok"
STATUS_FAILED = "failed"
STATUS_NOTHING = "nothing-to-correct"
STATUS_INTERRUPTED = "interrupted"  # the batch was stopped before this survey finished
COMPLETE_MARKER = "batch_row.json"  # in a survey's folder: it finished, and what its row said (--resume)

#: What the CLI returns when every job ran but at least one failed (0: none failed).
EXIT_SOME_FAILED = 4

SUMMARY_FILES = ("batch_summary.csv", "batch_summary.json")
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
_MESSAGE_CHARS = 400  # one-line error messages in the summary are cut here


@dataclass(frozen=True)
class BatchJob:
    """One survey of a campaign; paths are absolute (workers may run in another folder)."""

    name: str
    survey: Path
    trajectory: Path
    config_path: Path | None = None
    reference: Path | None = None
    control: Path | None = None


@dataclass(frozen=True)
class BatchRow:
    """What one job reports back from its worker: a few numbers, never the point slices."""

    name: str
    status: str  # ok / failed / nothing-to-correct
    exit_code: int  # 0 ok; else the exit code of the error's kind (3: nothing to correct)
    time_s: float | None  # wall time of the job on its worker
    stems: int | None = None  # stems in the corrected cloud
    landmarks: int | None = None  # stems seen on 2+ passes, last round
    observations_used: int | None = None  # observations associated in the last round
    correction_mean_m: float | None = None  # horizontal correction of the trajectory, mean
    correction_max_m: float | None = None  # ... and max
    error: str = ""  # one-line message when not ok
    out_dir: str = ""
    trajectory_sha256: str = ""  # fingerprint of the corrected trajectory (time, xyz, quat float64)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


#: progress(row, done, total), called in the client as each job finishes.
BatchProgress = Callable[[BatchRow, int, int], None]


@dataclass(frozen=True)
class BatchSummary:
    """The rows of a batch in manifest order, with the cluster they ran on."""

    rows: tuple[BatchRow, ...]
    wall_time_s: float
    scheduler: str  # "a local cluster (N workers x T threads)" or "ADDRESS (N workers)"
    out_dir: str

    def counts(self) -> dict[str, int]:
        return {
            s: sum(r.status == s for r in self.rows)
            for s in (STATUS_OK, STATUS_FAILED, STATUS_NOTHING, STATUS_INTERRUPTED)
        }

    @property
    def exit_code(self) -> int:
        """0 when no job failed (nothing-to-correct is an outcome, not a failure), else 4."""
        return EXIT_SOME_FAILED if self.counts()[STATUS_FAILED] else 0

    def to_dict(self) -> dict:
        return {
            "jobs": [r.to_dict() for r in self.rows],
            "counts": self.counts(),
            "wall_time_s": self.wall_time_s,
            "scheduler": self.scheduler,
            "out_dir": self.out_dir,
        }

    def to_text(self) -> str:
        """An aligned table, one line per survey, and a closing count."""
        header = ("name", "status", "stems", "landmarks", "obs used", "corr mean m", "corr max m", "time s", "error")
        lines = [header]
        for r in self.rows:
            status = r.status if r.status == STATUS_OK else f"{r.status} ({r.exit_code})"
            lines.append(
                (
                    r.name,
                    status,
                    _cell(r.stems),
                    _cell(r.landmarks),
                    _cell(r.observations_used),
                    _cell(r.correction_mean_m, 3),
                    _cell(r.correction_max_m, 3),
                    _cell(r.time_s, 1),
                    r.error,
                )
            )
        widths = [max(len(line[i]) for line in lines) for i in range(len(header) - 1)]
        numeric = range(2, 8)
        text = []
        for line in lines:
            cells = [c.rjust(w) if i in numeric else c.ljust(w) for i, (c, w) in enumerate(zip(line, widths))]
            text.append("  ".join(cells + [line[-1]]).rstrip())
        c = self.counts()
        stopped = f", {c[STATUS_INTERRUPTED]} interrupted" if c[STATUS_INTERRUPTED] else ""
        text.append(
            f"{_plural(len(self.rows), 'survey')}: {c[STATUS_OK]} ok, {c[STATUS_FAILED]} failed, "
            f"{c[STATUS_NOTHING]} nothing to correct{stopped}; {self.wall_time_s:.1f} s on {self.scheduler}"
        )
        return "\n".join(text)


def _cell(value: float | int | None, decimals: int = 0) -> str:
    if value is None:
        return "-"
    return f"{value:.{decimals}f}" if decimals else str(value)


# ---------------------------------------------------------------------------------------------------
# Manifests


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
    problems = _check_jobs(jobs, where)
    if problems:
        shown = problems[:20] + ([f"... and {len(problems) - 20} more"] if len(problems) > 20 else [])
        raise InputFormatError(f"manifest {path} has {len(problems)} problem(s):\n  " + "\n  ".join(shown))
    return tuple(jobs)


def _read_manifest_csv(path: Path) -> tuple[list[BatchJob], list[str]]:
    """Rows of a CSV manifest, with 'FILE line N (name)' for each, before any file check."""
    base = path.resolve().parent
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
    header_line, header = records[0]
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
    if len(records) == 1:
        raise InputFormatError(f"manifest {path} lists no survey below its header")
    jobs, where = [], []
    for line, row in records[1:]:
        if len(row) != len(header):
            raise InputFormatError(
                f"{path.name} line {line}: {len(row)} fields, the header has {len(header)} ({','.join(header)})"
            )
        cell = dict(zip(header, row))
        label = f"{path.name} line {line} ({cell['name'] or 'no name'})"
        empty = [key for key in REQUIRED_COLUMNS if not cell[key]]
        if empty:
            raise InputFormatError(
                f"{label}: empty {', '.join(empty)} field; each row needs {', '.join(REQUIRED_COLUMNS)}"
            )
        rel = {key: (base / Path(cell[key]).expanduser()).resolve() for key in MANIFEST_COLUMNS[1:] if cell.get(key)}
        jobs.append(
            BatchJob(
                cell["name"],
                rel["survey"],
                rel["trajectory"],
                rel.get("config"),
                rel.get("reference"),
                rel.get("control"),
            )
        )
        where.append(label)
    return jobs, where


def _read_manifest_folder(path: Path) -> tuple[list[BatchJob], list[str]]:
    """One job per survey subfolder, by the rule in :func:`read_manifest`."""
    jobs, where, problems = [], [], []
    folders = sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith("."))
    for folder in folders:
        if any((folder / name).exists() for name in SUMMARY_FILES):
            logger.info("skipping %s: it holds the outputs of an earlier batch", folder)
            continue
        files = sorted(p for p in folder.iterdir() if p.is_file())
        label = f"subfolder {folder.name}/"
        surveys = [p for p in files if p.suffix.lower() in SURVEY_SUFFIXES]
        if len(surveys) != 1:
            found = ", ".join(p.name for p in surveys) if surveys else "none"
            problems.append(
                f"{label}: holds {len(surveys)} *.las/*.laz files ({found}); each survey folder "
                "needs exactly one (or list the surveys in a CSV manifest)"
            )
            continue
        named = [p for p in files if p.name.lower() in TRAJECTORY_NAMES]
        others = [
            p
            for p in files
            if p.suffix.lower() in TRAJECTORY_SUFFIXES and p.name.lower() not in (REFERENCE_NAME, CONTROL_NAME)
        ]
        candidates = named if named else others
        if len(candidates) != 1:
            found = ", ".join(p.name for p in candidates) if candidates else "none"
            problems.append(
                f"{label}: cannot tell the trajectory ({found}); name it trajectory.csv or "
                "trajectory.txt, or list the surveys in a CSV manifest"
            )
            continue
        config = folder / CONFIG_NAME
        reference = next((p for p in files if p.name.lower() == REFERENCE_NAME), None)
        control = next((p for p in files if p.name.lower() == CONTROL_NAME), None)
        jobs.append(
            BatchJob(
                folder.name,
                surveys[0].resolve(),
                candidates[0].resolve(),
                config.resolve() if config.is_file() else None,
                reference.resolve() if reference else None,
                control.resolve() if control else None,
            )
        )
        where.append(label)
    if problems:
        raise InputFormatError(f"manifest folder {path} has {len(problems)} problem(s):\n  " + "\n  ".join(problems))
    if not jobs:
        raise InputFormatError(
            f"manifest folder {path} holds no survey subfolder (one *.laz/*.las and its trajectory.csv each)"
        )
    return jobs, where


def _check_jobs(jobs: Iterable[BatchJob], where: list[str] | None = None) -> list[str]:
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


# ---------------------------------------------------------------------------------------------------
# Running


def run_batch(
    jobs: Iterable[BatchJob],
    out_dir: str | Path,
    config: Config | None = None,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    threads_per_worker: int = 1,
    overwrite: bool = False,
    resume: bool = False,
    progress: BatchProgress | None = None,
) -> BatchSummary:
    """Correct every job on a Dask cluster; write ``out_dir/NAME/`` per job and the batch summary.

    Parameters
    ----------
    jobs : from :func:`read_manifest` (or built by hand: names and files are checked again).
    out_dir : folder for one subfolder per job (created) and ``batch_summary.csv``/``.json``.
    config : batch configuration (defaults when None); a job's ``config_path`` replaces it for that job.
        A job whose config does not load fails on its own, before it is sent to a worker.
    scheduler : address of a running Dask scheduler (``tcp://host:8786``); None starts a local cluster.
        Its workers must import this forestslam and see the same paths (absolute, on shared storage).
    workers : processes of the local cluster (default 1); ignored with ``scheduler``.
    threads_per_worker : corrections run side by side in one worker process (default 1).
    overwrite : accept non-empty job subfolders and an earlier summary; a job's folder is replaced as a
        whole when the job succeeds (a failed job leaves the earlier run's folder as it was).
    resume : skip the jobs an earlier run of this batch finished (their folder holds ``batch_row.json``,
        whose row is reported again); run the others, replacing what an unfinished job left.
    progress : ``progress(row, done, total)``, called as each job finishes.

    Returns
    -------
    BatchSummary, rows in job order. A job's error becomes a "failed" row (or "nothing-to-correct");
    only problems of the batch itself raise. Interrupted (Ctrl-C, SIGTERM), the summary is written with
    the jobs not finished as "interrupted", and the KeyboardInterrupt goes on.

    Raises
    ------
    InputFormatError : duplicate or unsafe names, missing files.
    OutputError : non-empty subfolders without ``overwrite``, an output folder holding an input.
    ClusterError : the scheduler cannot be reached or the local cluster does not start.

    Notes
    -----
    The local cluster spawns worker processes, which import the caller's main module again: a script
    that calls this must do so under ``if __name__ == "__main__":``.
    """
    jobs = tuple(
        dataclasses.replace(j, survey=Path(j.survey).resolve(), trajectory=Path(j.trajectory).resolve()) for j in jobs
    )
    if not jobs:
        raise InputFormatError("the batch holds no job")
    problems = _check_jobs(jobs)
    if problems:
        raise InputFormatError(f"{len(problems)} problem(s) with the jobs:\n  " + "\n  ".join(problems))
    out = Path(out_dir).resolve()
    done_before = _finished_earlier(out, jobs) if resume else {}
    _check_out_dir(out, jobs, overwrite or resume, skip=set(done_before))
    cfg = config if config is not None else Config()
    t0 = time.perf_counter()
    rows: dict[str, BatchRow] = {}
    total = len(jobs)

    def finished(row: BatchRow) -> None:
        rows[row.name] = row
        logger.info(
            "%s: %s in %s s%s", row.name, row.status, _cell(row.time_s, 1), f" ({row.error})" if row.error else ""
        )
        if progress is not None:
            progress(row, len(rows), total)

    for name, row in done_before.items():
        finished(row)
    # 1. Each job's configuration, loaded here so a bad TOML fails its job at once.
    job_cfg: dict[str, Config] = {}
    for job in jobs:
        if job.name in done_before:
            continue
        try:
            job_cfg[job.name] = load_config(job.config_path) if job.config_path else cfg
        except ForestSlamError as exc:
            finished(_failure_row(job, out, exc, None))
    # 2. The cluster: an existing scheduler, or a local one for this batch (none when every job is done).
    interrupted, where = False, "no cluster (every survey had finished)"
    if job_cfg:
        interrupted, where = _run_on_cluster(
            jobs, job_cfg, out, overwrite or resume, scheduler, workers, threads_per_worker, finished
        )
    if interrupted:
        # What finished stays (each folder is whole), also a job that ended while the cluster closed; the
        # summary says which, and --resume goes on from there.
        late = _finished_earlier(out, tuple(j for j in jobs if j.name not in rows))
        for job in jobs:
            rows.setdefault(
                job.name,
                late.get(job.name)
                or BatchRow(
                    job.name,
                    STATUS_INTERRUPTED,
                    130,
                    None,
                    error="the batch was interrupted before this survey finished",
                ),
            )
        _write_summary_quietly(
            BatchSummary(tuple(rows[j.name] for j in jobs), time.perf_counter() - t0, where, str(out)), out
        )
        raise KeyboardInterrupt
    summary = BatchSummary(tuple(rows[j.name] for j in jobs), time.perf_counter() - t0, where, str(out))
    # 5. The summary, each file complete or absent.
    out.mkdir(parents=True, exist_ok=True)
    write_batch_summary(summary, out)
    return summary


def _run_on_cluster(
    jobs: tuple[BatchJob, ...],
    job_cfg: dict[str, Config],
    out: Path,
    overwrite: bool,
    scheduler: str | None,
    workers: int | None,
    threads_per_worker: int,
    finished: Callable[[BatchRow], None],
) -> tuple[bool, str]:
    """Steps 3-4 of :func:`run_batch`: every job with a config as a task, rows as they finish.
    Returns (interrupted, where the jobs ran)."""
    from distributed import as_completed

    with _dask_logs_at_warning():
        cluster, client, where = _connect(scheduler, workers, threads_per_worker)
        futures = []
        job_of: dict[str, BatchJob] = {}
        interrupted = False
        try:
            # 3. One task per job; a unique key, as a shared scheduler may hold another batch's job of that name.
            for job in jobs:
                if job.name in job_cfg:
                    fut = client.submit(
                        run_job,
                        job,
                        str(out),
                        job_cfg[job.name],
                        overwrite,
                        key=f"forestslam-{job.name}-{uuid.uuid4().hex[:8]}",
                        pure=False,
                    )
                    job_of[fut.key] = job
                    futures.append(fut)
            # 4. Rows as jobs finish. run_job turns every error into a row, so a task that raises here lost
            # its worker (crash, out of memory) or could not run there (forestslam not importable).
            for fut in as_completed(futures):
                try:
                    row = fut.result()
                except Exception as exc:  # noqa: BLE001 - whatever happened on the cluster fails one job only
                    row = _failure_row(job_of[fut.key], out, exc, None, prefix="on the cluster: ")
                finished(row)
        except KeyboardInterrupt:
            # Cancelled jobs' workers are stopped with the cluster: their complaints are no news.
            logging.getLogger("distributed").setLevel(logging.CRITICAL)
            interrupted = True
        finally:
            for fut in futures:
                fut.cancel()
            client.close()
            if cluster is not None:
                cluster.close()
    return interrupted, where


def _write_summary_quietly(summary: BatchSummary, out: Path) -> None:
    """The summary of an interrupted batch: written if it can be, never an error of its own."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        write_batch_summary(summary, out)
    except (OSError, ForestSlamError, KeyboardInterrupt):  # a second Ctrl-C, a full disk: the interrupt wins
        logger.warning("the summary of the interrupted batch could not be written to %s", out)


def _finished_earlier(out: Path, jobs: tuple[BatchJob, ...]) -> dict[str, BatchRow]:
    """The jobs whose folder holds a readable completion marker, with the row it recorded."""
    done = {}
    for job in jobs:
        marker = out / job.name / COMPLETE_MARKER
        try:
            recorded = json.loads(marker.read_text(encoding="utf-8"))
            row = BatchRow(**{f.name: recorded[f.name] for f in dataclasses.fields(BatchRow) if f.name in recorded})
        except (OSError, ValueError, TypeError):  # absent, or written by something else: run the job again
            continue
        if row.status == STATUS_OK and row.name == job.name:
            done[job.name] = row
    return done


def run_job(job: BatchJob, out_dir: str, config: Config, overwrite: bool = False) -> BatchRow:
    """Correct one job into ``out_dir/NAME`` (runs on a worker); every error becomes the row's status.
    The job's folder is whole or absent (:func:`forestslam.correct`): a failed job leaves no folder, or
    the earlier run's as it was."""
    from .api import correct
    from .io.jsonio import write_json

    t0 = time.perf_counter()
    sub = Path(out_dir) / job.name
    try:
        result = correct(
            job.survey,
            job.trajectory,
            sub,
            config,
            control_path=job.control,
            reference=job.reference,
            overwrite=overwrite,
        )
        s = result.summary()
        row = BatchRow(
            job.name,
            STATUS_OK,
            0,
            time.perf_counter() - t0,
            stems=s.stems,
            landmarks=s.landmarks,
            observations_used=s.observations_used,
            correction_mean_m=s.correction_mean_m,
            correction_max_m=s.correction_max_m,
            out_dir=str(sub),
            trajectory_sha256=trajectory_digest(result.corrected_trajectory),
        )
        write_json(sub / COMPLETE_MARKER, row.to_dict())  # the folder is whole: mark it finished for --resume
        return row
    except Exception as exc:  # noqa: BLE001 - one survey's failure, of any kind, must not stop the batch
        logger.debug("job %s failed", job.name, exc_info=True)
        return _failure_row(job, Path(out_dir), exc, time.perf_counter() - t0)


def trajectory_digest(trajectory) -> str:
    """SHA-256 of a trajectory's time, position and quaternion arrays (float64): equal digests, equal poses."""
    h = hashlib.sha256()
    for a in (trajectory.time_s, trajectory.xyz_m, trajectory.quat_xyzw):
        h.update(memoryview(a.astype("<f8", copy=False).tobytes()))
    return h.hexdigest()


def _failure_row(job: BatchJob, out: Path, exc: BaseException, time_s: float | None, prefix: str = "") -> BatchRow:
    if isinstance(exc, ForestSlamError):
        message, code = str(exc), exc.exit_code
    else:  # a bug or a library's own error: keep its type, as the CLI's internal-error message does
        message, code = f"{type(exc).__name__}: {exc}", 1
    message = prefix + " ".join(message.split())
    if len(message) > _MESSAGE_CHARS:
        message = message[: _MESSAGE_CHARS - 3] + "..."
    status = STATUS_NOTHING if isinstance(exc, NothingToCorrectError) else STATUS_FAILED
    return BatchRow(job.name, status, code, time_s, error=message, out_dir=str(out / job.name))


def _check_out_dir(out: Path, jobs: tuple[BatchJob, ...], overwrite: bool, skip: Collection[str] = ()) -> None:
    """Refuse earlier results in ``out`` unless ``overwrite``, and output folders that hold an input;
    the jobs in ``skip`` (finished earlier, resumed) are left alone."""
    if out.exists() and not out.is_dir():
        raise OutputError(f"output {out} exists and is not a folder")
    busy = [n for n in SUMMARY_FILES if (out / n).exists()]
    for job in jobs:
        if job.name in skip:
            continue
        sub = out / job.name
        if sub.exists() and not sub.is_dir():
            raise OutputError(f"{sub} exists and is not a folder; remove it or rename job {job.name!r}")
        if sub.is_dir() and any(sub.iterdir()):
            busy.append(job.name + "/")
        for p in (job.survey, job.trajectory):
            if p.parent == sub.resolve():
                raise OutputError(
                    f"output folder {sub} holds the input {p.name} of job {job.name!r}; choose another output folder"
                )
    if busy and not overwrite:
        shown = ", ".join(busy[:5]) + (f" and {len(busy) - 5} more" if len(busy) > 5 else "")
        raise OutputError(
            f"{out} already holds results ({shown}); pass --resume to go on where an earlier run "
            "stopped, --overwrite (overwrite=True) to replace them, or choose another output folder"
        )


@contextlib.contextmanager
def _dask_logs_at_warning() -> Iterator[None]:
    """Keep Dask's INFO chatter out of the application's log handlers unless forestslam logs at DEBUG.

    Imported after the application configured logging (as the CLI does), ``distributed`` logs at INFO
    through the application's handlers instead of its own. Enter after importing ``distributed``.
    """
    dask_logger = logging.getLogger("distributed")
    old = dask_logger.level
    if dask_logger.propagate and not logger.isEnabledFor(logging.DEBUG):
        dask_logger.setLevel(max(dask_logger.getEffectiveLevel(), logging.WARNING))
    try:
        yield
    finally:
        dask_logger.setLevel(old)


def _connect(scheduler: str | None, workers: int | None, threads_per_worker: int):
    """(cluster or None, client, description) for an existing scheduler or a new local cluster."""
    import dask
    from distributed import Client, LocalCluster

    if scheduler is not None:
        if workers is not None:
            logger.warning("workers=%d ignored: the scheduler at %s has its own workers", workers, scheduler)
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as exc:  # ValueError: a malformed address
            raise ClusterError(
                f"cannot reach the Dask scheduler at {scheduler}: {exc}; start one with "
                "'dask scheduler' and 'dask worker ADDRESS', or omit the address for a local "
                "cluster"
            ) from None
        n = len(client.scheduler_info().get("workers", {}))
        if n == 0:
            logger.warning("the scheduler at %s has no workers yet: jobs wait until one connects", scheduler)
        return None, client, f"{scheduler} ({_plural(n, 'worker')})"
    n_workers = workers or 1
    if n_workers < 1 or threads_per_worker < 1:
        raise ClusterError(f"workers = {n_workers} and threads_per_worker = {threads_per_worker} must be >= 1")
    # Default: one worker process running one correction at a time. A correction is not a small task:
    # it streams the whole cloud (memory grows with the survey) and its native parts (lazrs, open3d,
    # BLAS) already use several cores, so two side by side on one machine mostly compete for memory and
    # cores. Processes, not threads: a crash or leak in native code stays in its worker, and the GIL is
    # not shared. Dask pins OpenMP/BLAS to 1 thread per worker; give each worker its share of the cores.
    cores = str(max(1, (os.cpu_count() or 1) // (n_workers * threads_per_worker)))
    threads_env = {k: cores for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    saved = {k: os.environ.get(k) for k in threads_env}
    with _signals_held_while_starting() as held:
        try:
            with dask.config.set({f"distributed.nanny.pre-spawn-environ.{k}": v for k, v in threads_env.items()}):
                # Workers' Dask logs only with --verbose: a job's own errors come back in its row, and a
                # stopped batch would otherwise print every worker's complaint about its closed connections.
                cluster = LocalCluster(
                    n_workers=n_workers,
                    threads_per_worker=threads_per_worker,
                    processes=True,
                    dashboard_address=None,
                    silence_logs=(logging.WARNING if logger.isEnabledFor(logging.DEBUG) else logging.CRITICAL),
                )
        except Exception as exc:  # noqa: BLE001 - ports, forks, limits: all mean "no cluster"
            if held:  # stopped while it started: the stop, not a cluster problem, is the news
                _forget_unstarted_clusters()
                cluster = None
            else:
                raise ClusterError(
                    f"cannot start a local Dask cluster of {n_workers} workers: {type(exc).__name__}: {exc}"
                ) from None
        finally:
            # The nanny sets these in this process too, before spawning; give the caller its own back.
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        if held and cluster is not None:
            cluster.close()
    # A stop held during the start is delivered now (the handlers are back): KeyboardInterrupt.
    for sig in held:
        signal.raise_signal(sig)
    assert cluster is not None
    shape = f"{_plural(n_workers, 'worker')} x {_plural(threads_per_worker, 'thread')}"
    return cluster, Client(cluster), f"a local cluster ({shape})"


@contextlib.contextmanager
def _signals_held_while_starting() -> Iterator[list[int]]:
    """While a local cluster starts: SIGINT ignored (the workers inherit "ignore SIGINT" across exec, so
    Ctrl-C in a terminal, which reaches the whole process group, is handled by this process alone instead
    of every worker printing a traceback) and SIGTERM held (a scheduler's stop arriving mid-start would
    leave a half-built cluster). Yields the list of signals held, for the caller to deliver after."""
    held: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield held
        return
    previous_int = signal.signal(signal.SIGINT, signal.SIG_IGN)
    previous_term = signal.signal(signal.SIGTERM, lambda signum, frame: held.append(signum))
    try:
        yield held
    finally:
        signal.signal(signal.SIGINT, previous_int)
        signal.signal(signal.SIGTERM, previous_term)


def _forget_unstarted_clusters() -> None:
    """A cluster whose start was cut short cannot be closed; Dask would try at exit and print a traceback."""
    import atexit

    from distributed.deploy import spec

    atexit.unregister(spec.close_clusters)


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def write_batch_summary(summary: BatchSummary, out_dir: str | Path) -> None:
    """Write ``batch_summary.csv`` (one row per job) and ``batch_summary.json``, each atomically."""
    from .io.atomic import write_text
    from .io.jsonio import write_json

    out = Path(out_dir)
    columns = [f.name for f in dataclasses.fields(BatchRow)]
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for r in summary.rows:
        writer.writerow(
            ["" if v is None else (f"{v:.6f}" if isinstance(v, float) else v) for v in (getattr(r, c) for c in columns)]
        )
    write_text(out / SUMMARY_FILES[0], buf.getvalue())
    write_json(out / SUMMARY_FILES[1], summary.to_dict())
