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

Modules: ``manifest`` (the jobs and their checks), ``run`` (the jobs on the cluster, one row each),
``cluster`` (the Dask scheduler or local cluster), ``summary`` (rows, the summary and its files).
"""

from ..errors import ClusterError
from .manifest import MANIFEST_COLUMNS, REQUIRED_COLUMNS, BatchJob, read_manifest
from .run import COMPLETE_MARKER, run_batch, run_job, trajectory_digest
from .summary import (
    EXIT_SOME_FAILED,
    STATUS_FAILED,
    STATUS_INTERRUPTED,
    STATUS_NOTHING,
    STATUS_OK,
    SUMMARY_FILES,
    BatchProgress,
    BatchRow,
    BatchSummary,
    write_batch_summary,
)

__all__ = [
    "COMPLETE_MARKER",
    "EXIT_SOME_FAILED",
    "MANIFEST_COLUMNS",
    "REQUIRED_COLUMNS",
    "STATUS_FAILED",
    "STATUS_INTERRUPTED",
    "STATUS_NOTHING",
    "STATUS_OK",
    "SUMMARY_FILES",
    "BatchJob",
    "BatchProgress",
    "BatchRow",
    "BatchSummary",
    "ClusterError",
    "read_manifest",
    "run_batch",
    "run_job",
    "trajectory_digest",
    "write_batch_summary",
]
