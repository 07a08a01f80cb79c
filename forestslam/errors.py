"""Exception hierarchy: one root, one subclass per kind of failure.

The CLI catches :class:`ForestSlamError` once and prints its message; anything else is a bug.
Each subclass carries the exit code the CLI returns for it (documented in the README).
"""

from __future__ import annotations


class ForestSlamError(Exception):
    """Root of every error forestslam raises on purpose."""

    exit_code = 1


class InputFormatError(ForestSlamError):
    """An input file is missing, unreadable, or its content is malformed."""

    exit_code = 2


class TimeBaseError(InputFormatError):
    """Cloud and trajectory times do not line up (GPS week seconds vs adjusted standard GPS time, offsets)."""


class ConfigError(ForestSlamError):
    """A configuration key is unknown, of the wrong type or out of its allowed range."""

    exit_code = 2


class OutputError(ForestSlamError):
    """An output cannot be written (exists, is the input, folder unwritable, disk full)."""

    exit_code = 2


class NothingToCorrectError(ForestSlamError):
    """The survey offers nothing the correction can use (no stems, no revisits)."""

    exit_code = 3


class OptimizationError(ForestSlamError):
    """The pose-graph optimization failed or diverged."""

    exit_code = 1


class ClusterError(ForestSlamError):
    """The Dask scheduler cannot be reached or the local cluster cannot start."""

    exit_code = 2


class BatchFailedError(ForestSlamError):
    """Every survey of a batch ran but some failed (the summary holds their messages)."""

    exit_code = 4
