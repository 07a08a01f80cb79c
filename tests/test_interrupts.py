"""Interrupts end with 130 (SIGINT) or 143 (SIGTERM) and a message that is true, however they arrive."""

from __future__ import annotations

import os
import signal
import sys

import pytest

from forestslam import cli
from forestslam.cli import main


def _interrupt_wrapped_in(error_type):
    """What lazrs and numba do with a Ctrl-C that arrives inside them: another error on the way out."""

    def run(*args, **kwargs):
        try:
            os.kill(os.getpid(), signal.SIGINT)  # its handler runs at the next bytecode
            for _ in range(1000):
                pass
        except KeyboardInterrupt:
            raise error_type("CPUDispatcher(<function _cast>) returned a result with an exception set") from None
        pytest.fail("SIGINT did not arrive")

    return run


@pytest.mark.parametrize("error_type", [SystemError, OSError])
def test_an_interrupt_a_library_wraps_into_its_own_error_is_still_an_interrupt(
    tmp_path, monkeypatch, capsys, error_type
):
    monkeypatch.setattr("forestslam.api.detect_stems", _interrupt_wrapped_in(error_type))
    (tmp_path / "cloud.laz").write_bytes(b"")
    code = main(["stems", str(tmp_path / "cloud.laz"), "--out", str(tmp_path / "stems.csv")])
    err = capsys.readouterr().err
    assert code == 130, err
    assert err.strip().splitlines()[-1] == "interrupted: no output was finished; partial files were removed"
    assert "internal error" not in err and "Traceback" not in err
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the CLI leaves it as it found it


def test_an_interrupt_after_the_output_folder_is_complete_says_so(tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"

    class Finished:
        accuracy = None

        def summary(self):
            raise KeyboardInterrupt  # Ctrl-C while the summary is printed

    def finished(survey, trajectory, out_dir, *args, **kwargs):
        out_dir.mkdir()
        (out_dir / "report.json").write_text("{}")
        return Finished()

    monkeypatch.setattr("forestslam.api.correct", finished)
    code = main(["correct", str(tmp_path / "s.laz"), "--trajectory", str(tmp_path / "t.csv"), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 130
    assert err.strip().splitlines()[-1] == f"interrupted: {out} had been written completely before it"


def _interrupt_inside_a_ctypes_callback(*args, **kwargs):
    """What llvmlite does while numba loads a cached kernel: Python code called back from C, where a
    KeyboardInterrupt cannot propagate (ctypes reports it as "Exception ignored ..." and goes on)."""
    import ctypes
    import time

    def callback():
        os.kill(os.getpid(), signal.SIGINT)  # its handler runs at the next bytecode, inside the callback
        for _ in range(1000):
            pass

    ctypes.CFUNCTYPE(None)(callback)()
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:  # the run goes on after the callback: the interrupt must come again
        pass
    pytest.fail("the interrupt lost in the callback did not come again")


def test_an_interrupt_a_ctypes_callback_swallows_comes_again(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("forestslam.api.detect_stems", _interrupt_inside_a_ctypes_callback)
    (tmp_path / "cloud.laz").write_bytes(b"")
    code = main(["stems", str(tmp_path / "cloud.laz"), "--out", str(tmp_path / "stems.csv")])
    err = capsys.readouterr().err
    assert code == 130, err
    assert err.strip().splitlines() == ["interrupted: no output was finished; partial files were removed"], err
    assert sys.unraisablehook is not cli._interrupt_lost_in_a_callback  # the CLI leaves it as it found it


@pytest.mark.parametrize("argv", [["--verbose", "scenes"], ["scenes", "--verbose"], ["scenes", "-v"]])
def test_verbose_is_accepted_before_and_after_the_subcommand(argv, capsys):
    assert main(argv) == 0
    assert "sparse_pine" in capsys.readouterr().out
