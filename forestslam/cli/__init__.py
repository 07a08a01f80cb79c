"""Command line: ``forestslam COMMAND ...`` (the commands are in :mod:`.commands`). Errors are caught
once, here, and become an exit code and a one-line message.

Exit codes: 0 success, 1 internal error (a bug: run with --verbose and report it), 2 bad input,
configuration or output location, 3 nothing to correct, 4 some surveys of a batch failed, 130 interrupted
(Ctrl-C), 143 terminated (SIGTERM, e.g. a job scheduler's time limit). An interrupted or terminated run
leaves no half-written output.

The signal handlers are installed before anything heavy is imported, so even a Ctrl-C while numpy,
scipy or GTSAM load ends with the interrupt's message rather than a traceback.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading

from .state import STATE as _state

_INTERRUPTED = "no output was finished; partial files were removed"
_other_unraisable = sys.__unraisablehook__  # the hook main() found, for everything but a lost interrupt


def _raise_on_sigterm(signum, frame) -> None:
    _state["terminated"] = True
    raise KeyboardInterrupt  # unwinds like Ctrl-C: every partial file is removed on the way out


def _raise_on_sigint(signum, frame) -> None:
    # Remembered, because a library may wrap the KeyboardInterrupt into an error of its own on the way
    # out (lazrs: "IoError: Failed to call write"; numba: "SystemError: CPUDispatcher ... returned a
    # result with an exception set"): whatever arrives then is the interrupt, not a failure.
    _state["interrupted"] = True
    raise KeyboardInterrupt


def _interrupt_lost_in_a_callback(unraisable) -> None:
    """sys.unraisablehook: an interrupt raised where Python cannot pass it on (a ctypes callback: llvmlite
    calls one while numba loads a cached kernel) would be printed as "Exception ignored ... Traceback" and
    the run would go on. Send the signal again, from a thread, so it arrives once the callback returned."""
    if isinstance(unraisable.exc_value, KeyboardInterrupt) and (_state["interrupted"] or _state["terminated"]):
        again = signal.SIGTERM if _state["terminated"] else signal.SIGINT
        threading.Timer(0.01, os.kill, (os.getpid(), again)).start()
        return
    _other_unraisable(unraisable)


def _verbose_first(argv: list[str]) -> list[str]:
    """--verbose / -v is an option of the app; accept it after the subcommand too (not after "--")."""
    end = argv.index("--") if "--" in argv else len(argv)
    flags = [a for a in argv[:end] if a in ("--verbose", "-v")]
    return flags + [a for a in argv[:end] if a not in ("--verbose", "-v")] + argv[end:]


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the app, map errors to exit codes and one-line messages."""
    # A scheduler's time limit or `kill` sends SIGTERM, whose default ends the process at once and
    # leaves hidden staging folders and .partial files behind.
    _state["terminated"] = _state["interrupted"] = False
    _state["finished"] = None
    argv = _verbose_first(list(sys.argv[1:] if argv is None else argv))
    previous = signal.signal(signal.SIGTERM, _raise_on_sigterm)
    previous_int = signal.signal(signal.SIGINT, _raise_on_sigint)
    global _other_unraisable
    _other_unraisable, sys.unraisablehook = sys.unraisablehook, _interrupt_lost_in_a_callback
    try:
        try:
            code = _run(argv)
        except KeyboardInterrupt:  # arrived while an error was being reported
            code = 130
        if code == 130 or _state["terminated"] or _state["interrupted"]:
            what = _INTERRUPTED if _state["finished"] is None else _state["finished"]
            print(f"{'terminated' if _state['terminated'] else 'interrupted'}: {what}", file=sys.stderr, flush=True)
            return 143 if _state["terminated"] else 130
        return code
    finally:
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, previous_int)
        sys.unraisablehook = _other_unraisable


def _run(argv: list[str] | None) -> int:
    """The app, its errors mapped to exit codes and one-line messages; 130 for an interrupt."""
    try:
        import typer

        from ..errors import ForestSlamError
        from .commands import app
    except KeyboardInterrupt:  # while the libraries load
        return 130
    try:
        code = app(args=argv, standalone_mode=False)
        # typer turns KeyboardInterrupt into Exit(130) and, non-standalone, returns it
        return code if isinstance(code, int) else 0
    except ForestSlamError as exc:
        if _state["interrupted"] or _state["terminated"]:
            return 130
        if _state["verbose"]:
            logging.exception("error")
        typer.echo(f"error: {exc}", err=True)
        return exc.exit_code
    except KeyboardInterrupt:
        return 130
    except (typer.Exit, SystemExit) as exc:  # --help and the like
        code = getattr(exc, "exit_code", getattr(exc, "code", 0))
        return int(code or 0)
    except Exception as exc:  # noqa: BLE001 - the one place that turns bugs into a message
        # Usage errors of click (or the click that typer vendors): they know how to show themselves.
        if type(exc).__name__ == "Abort" or _state["interrupted"] or _state["terminated"]:
            return 130
        show = getattr(exc, "show", None)
        if callable(show) and isinstance(getattr(exc, "exit_code", None), int):
            show()
            return 2
        if _state["verbose"]:
            raise
        typer.echo(
            f"internal error: {type(exc).__name__}: {exc}\n"
            "This is a bug in forestslam; run again with --verbose and report the traceback.",
            err=True,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
