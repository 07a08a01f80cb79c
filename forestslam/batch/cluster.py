"""The Dask cluster a batch runs on: an existing scheduler, or a local cluster started for the batch."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
from typing import Iterator

from ..errors import ClusterError
from .summary import plural

logger = logging.getLogger(__name__)

_THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


@contextlib.contextmanager
def dask_logs_at_warning() -> Iterator[None]:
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


def connect(scheduler: str | None, workers: int | None, threads_per_worker: int):
    """(cluster or None, client, description) for an existing scheduler or a new local cluster."""
    from distributed import Client

    if scheduler is not None:
        return _connect_to_scheduler(scheduler, workers)
    n_workers = workers or 1
    if n_workers < 1 or threads_per_worker < 1:
        raise ClusterError(f"workers = {n_workers} and threads_per_worker = {threads_per_worker} must be >= 1")
    cluster = _start_local_cluster(n_workers, threads_per_worker)
    shape = f"{plural(n_workers, 'worker')} x {plural(threads_per_worker, 'thread')}"
    return cluster, Client(cluster), f"a local cluster ({shape})"


def _connect_to_scheduler(scheduler: str, workers: int | None):
    """(None, client, description) of a running scheduler; its workers are its own."""
    from distributed import Client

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
    return None, client, f"{scheduler} ({plural(n, 'worker')})"


def _start_local_cluster(n_workers: int, threads_per_worker: int):
    """A LocalCluster of worker processes, each with its share of the cores, deaf to Ctrl-C."""
    import dask
    from distributed import LocalCluster

    # Default: one worker process running one correction at a time. A correction is not a small task:
    # it streams the whole cloud (memory grows with the survey) and its native parts (lazrs, open3d,
    # BLAS) already use several cores, so two side by side on one machine mostly compete for memory and
    # cores. Processes, not threads: a crash or leak in native code stays in its worker, and the GIL is
    # not shared. Dask pins OpenMP/BLAS to 1 thread per worker; give each worker its share of the cores.
    cores = str(max(1, (os.cpu_count() or 1) // (n_workers * threads_per_worker)))
    threads_env = {k: cores for k in _THREAD_VARIABLES}
    saved = {k: os.environ.get(k) for k in threads_env}
    cluster = None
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
            if not held:
                raise ClusterError(
                    f"cannot start a local Dask cluster of {n_workers} workers: {type(exc).__name__}: {exc}"
                ) from None
            _forget_unstarted_clusters()  # stopped while it started: the stop, not the cluster, is the news
        finally:
            _restore_environment(saved)
        if held and cluster is not None:
            cluster.close()
    # A stop held during the start is delivered now (the handlers are back): KeyboardInterrupt.
    for sig in held:
        signal.raise_signal(sig)
    assert cluster is not None
    return cluster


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


def _restore_environment(saved: dict[str, str | None]) -> None:
    """The nanny sets the thread variables in this process too, before spawning: give the caller its own back."""
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
