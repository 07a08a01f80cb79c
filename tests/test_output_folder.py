"""An output folder is whole or absent: written in a staging folder, renamed into place when complete."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

import forestslam
from forestslam.errors import OutputError
from forestslam.io.output_folder import whole_or_absent


def _names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_a_finished_run_appears_whole_and_no_staging_folder_is_left(tmp_path):
    out = tmp_path / "new" / "deeper" / "out"
    with whole_or_absent(out, overwrite=False) as staging:
        assert staging.is_dir() and not out.exists() and not (tmp_path / "new").exists()
        (staging / "a.txt").write_text("a")
        (staging / "b.txt").write_text("b")
    assert _names(out) == ["a.txt", "b.txt"]
    assert _names(tmp_path) == ["new"]


@pytest.mark.parametrize("stop", [RuntimeError("disk on fire"), KeyboardInterrupt(), SystemExit(143)])
def test_a_failed_or_interrupted_run_leaves_nothing_not_even_the_parent_folder(tmp_path, stop):
    out = tmp_path / "parent" / "out"
    with pytest.raises(type(stop)):
        with whole_or_absent(out, overwrite=False) as staging:
            (staging / "corrected.laz").write_text("half")
            raise stop
    assert _names(tmp_path) == []


def test_overwrite_replaces_the_folder_as_a_whole_and_a_failure_keeps_the_old_one(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "report.html").write_text("from a run with --reference")
    (out / "report.json").write_text("old")
    with pytest.raises(ValueError):
        with whole_or_absent(out, overwrite=True) as staging:
            (staging / "report.json").write_text("new")
            raise ValueError("stopped")
    assert _names(out) == ["report.html", "report.json"] and (out / "report.json").read_text() == "old"
    with whole_or_absent(out, overwrite=True) as staging:
        (staging / "report.json").write_text("new")
    assert _names(out) == ["report.json"] and (out / "report.json").read_text() == "new"
    assert _names(tmp_path) == ["out"]


@pytest.mark.parametrize(
    "setup, overwrite, message",
    [
        (
            lambda out: (out.mkdir(), (out / "x").write_text("x")),
            False,
            "is not empty; pass --overwrite (overwrite=True in Python) to replace it as a whole",
        ),
        (lambda out: out.write_text("a file"), True, "exists and is not a folder"),
        (lambda out: (out.mkdir(), (out / "survey.laz").write_text("x")), True, "holds the input survey.laz"),
    ],
)
def test_folders_a_run_may_not_replace_are_refused_before_anything_is_written(tmp_path, setup, overwrite, message):
    out = tmp_path / "out"
    setup(out)
    before = _names(tmp_path)
    inputs = tuple(p for p in [out / "survey.laz"] if p.exists())
    with pytest.raises(OutputError, match=re.escape(message)):
        with whole_or_absent(out, overwrite=overwrite, inputs=inputs):
            pytest.fail("the block must not run")
    assert _names(tmp_path) == before


def test_the_api_refuses_a_non_empty_folder_unless_overwrite(tmp_path, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("keep me")
    ran = []
    monkeypatch.setattr("forestslam.pipeline.correct", lambda *a, **k: ran.append(1))
    with pytest.raises(OutputError, match="is not empty"):
        forestslam.correct(tmp_path / "survey.laz", tmp_path / "trajectory.csv", out)
    assert ran == [] and _names(out) == ["mine.txt"]


def test_a_staging_folder_of_a_killed_run_is_removed_by_the_next_run(tmp_path):
    import subprocess
    import sys

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)  # a process that has ended
    abandoned = tmp_path / f".out.forestslam-staging-{pid}"
    abandoned.mkdir()
    (abandoned / "corrected.laz").write_text("half")
    alive = tmp_path / f".out.forestslam-staging-{os.getpid()}x"  # not a pid: left alone
    alive.mkdir()
    with whole_or_absent(tmp_path / "out", overwrite=False) as staging:
        (staging / "report.json").write_text("{}")
    assert _names(tmp_path) == sorted([alive.name, "out"])
