"""Running a campaign: one :func:`forestslam.correct` per job on a Dask worker, rows back as they finish."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
import uuid
from pathlib import Path
from typing import Callable, Collection, Iterable

from ..config import Config, load_config
from ..errors import ForestSlamError, InputFormatError, NothingToCorrectError, OutputError
from .cluster import connect, dask_logs_at_warning
from .manifest import BatchJob, check_jobs
from .summary import (
    STATUS_FAILED,
    STATUS_INTERRUPTED,
    STATUS_NOTHING,
    STATUS_OK,
    SUMMARY_FILES,
    BatchProgress,
    BatchRow,
    BatchSummary,
    cell,
    write_batch_summary,
)

logger = logging.getLogger(__name__)

COMPLETE_MARKER = "batch_row.json"  # in a survey's folder: it finished, and what its row said (--resume)
_MESSAGE_CHARS = 400  # one-line error messages in the summary are cut here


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
    jobs = _checked_jobs(jobs)
    out = Path(out_dir).resolve()
    done_before = _finished_earlier(out, jobs) if resume else {}
    _check_out_dir(out, jobs, overwrite or resume, skip=set(done_before))
    cfg = config if config is not None else Config()
    t0 = time.perf_counter()
    rows: dict[str, BatchRow] = {}
    finished = _row_collector(rows, len(jobs), progress)
    for row in done_before.values():
        finished(row)
    # 1. Each job's configuration, loaded here so a bad TOML fails its job at once.
    job_cfg = _job_configs(jobs, cfg, out, done_before, finished)
    # 2. The cluster: an existing scheduler, or a local one for this batch (none when every job is done).
    interrupted, where = False, "no cluster (every survey had finished)"
    if job_cfg:
        interrupted, where = _run_on_cluster(
            jobs, job_cfg, out, overwrite or resume, scheduler, workers, threads_per_worker, finished
        )
    if interrupted:
        _write_interrupted_summary(jobs, rows, out, t0, where)
        raise KeyboardInterrupt
    summary = BatchSummary(tuple(rows[j.name] for j in jobs), time.perf_counter() - t0, where, str(out))
    # 5. The summary, each file complete or absent.
    out.mkdir(parents=True, exist_ok=True)
    write_batch_summary(summary, out)
    return summary


def _checked_jobs(jobs: Iterable[BatchJob]) -> tuple[BatchJob, ...]:
    """The jobs with absolute survey and trajectory paths, their names and files checked again."""
    jobs = tuple(
        dataclasses.replace(j, survey=Path(j.survey).resolve(), trajectory=Path(j.trajectory).resolve()) for j in jobs
    )
    if not jobs:
        raise InputFormatError("the batch holds no job")
    problems = check_jobs(jobs)
    if problems:
        raise InputFormatError(f"{len(problems)} problem(s) with the jobs:\n  " + "\n  ".join(problems))
    return jobs


def _row_collector(rows: dict[str, BatchRow], total: int, progress: BatchProgress | None) -> Callable[[BatchRow], None]:
    """``finished(row)``: keep a job's row in ``rows``, log it and report the progress."""

    def finished(row: BatchRow) -> None:
        rows[row.name] = row
        logger.info(
            "%s: %s in %s s%s", row.name, row.status, cell(row.time_s, 1), f" ({row.error})" if row.error else ""
        )
        if progress is not None:
            progress(row, len(rows), total)

    return finished


def _job_configs(
    jobs: tuple[BatchJob, ...],
    cfg: Config,
    out: Path,
    done_before: Collection[str],
    finished: Callable[[BatchRow], None],
) -> dict[str, Config]:
    """The configuration of every job still to run; a job whose config does not load is finished as failed."""
    job_cfg: dict[str, Config] = {}
    for job in jobs:
        if job.name in done_before:
            continue
        try:
            job_cfg[job.name] = load_config(job.config_path) if job.config_path else cfg
        except ForestSlamError as exc:
            finished(_failure_row(job, out, exc, None))
    return job_cfg


def _write_interrupted_summary(
    jobs: tuple[BatchJob, ...], rows: dict[str, BatchRow], out: Path, t0_s: float, where: str
) -> None:
    """The summary of a stopped batch: what finished stays (each folder is whole), also a job that ended
    while the cluster closed; the rest is 'interrupted', and --resume goes on from there."""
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
    summary = BatchSummary(tuple(rows[j.name] for j in jobs), time.perf_counter() - t0_s, where, str(out))
    _write_summary_quietly(summary, out)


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

    with dask_logs_at_warning():
        cluster, client, where = connect(scheduler, workers, threads_per_worker)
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
    from ..api import correct
    from ..io.jsonio import write_json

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
