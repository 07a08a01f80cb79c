"""Fault injection: `correct`, `simulate` and `batch` stopped at random moments leave their output folder
absent or complete, never half-written (issue 16).

Each command runs once undisturbed (its duration sets the range of moments), then again and again in a
child process stopped by SIGINT, SIGTERM or SIGKILL at moments spread evenly over that duration (and a
little beyond, when the folder has just been renamed into place). After each stop: the folder is absent,
or every file is there, report.json / scene.json parse and the cloud holds the right number of points;
the inputs are unchanged. ``FORESTSLAM_FAULT_MOMENTS`` sets the number of moments for ``correct`` and
``simulate`` (30 by default; two run at a time), ``FORESTSLAM_FAULT_MOMENTS_BATCH`` for ``batch`` (10 by
default: each run starts a Dask cluster; 30 pass too, in about 3 minutes).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from forestslam.batch import COMPLETE_MARKER, SUMMARY_FILES
from forestslam.io.las_header import read_las_info
from forestslam.outputs import OUTPUT_FILES
from forestslam.simulate.output import SURVEY_FILES

MOMENTS = int(os.environ.get("FORESTSLAM_FAULT_MOMENTS", "30"))
BATCH_MOMENTS = int(os.environ.get("FORESTSLAM_FAULT_MOMENTS_BATCH", "10"))
SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGKILL)
CLI = [sys.executable, "-c", "import sys; from forestslam.cli import main; sys.exit(main())"]


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _run(args: list[str], stop_after_s: float | None = None, sig: int = signal.SIGTERM) -> tuple[int, str]:
    child = subprocess.Popen(
        CLI + args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    if stop_after_s is not None:
        try:
            child.wait(timeout=stop_after_s)
        except subprocess.TimeoutExpired:
            os.killpg(child.pid, sig)  # the whole group, as Ctrl-C in a terminal does
    _, err = child.communicate(timeout=300)
    return child.returncode, err


def _visible(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if not p.name.startswith("."))


def _check_correct(out: Path, points: int) -> str:
    if not out.exists():
        return "absent"
    assert _visible(out) == sorted(OUTPUT_FILES), _visible(out)
    json.loads((out / "report.json").read_text())
    assert read_las_info(out / "corrected.laz").point_count == points
    return "complete"


def _check_simulate(out: Path) -> str:
    if not out.exists():
        return "absent"
    assert _visible(out) == sorted(SURVEY_FILES), _visible(out)
    scene = json.loads((out / "scene.json").read_text())
    assert read_las_info(out / "survey.laz").point_count == scene["summary"]["points"]
    return "complete"


def _check_batch(out: Path, points: dict[str, int]) -> str:
    if not out.exists():
        return "absent"
    states = []
    for name, n in points.items():
        folder = out / name
        if folder.exists():
            assert _visible(folder) == sorted([*OUTPUT_FILES, COMPLETE_MARKER]), _visible(folder)
            json.loads((folder / COMPLETE_MARKER).read_text())
            assert read_las_info(folder / "corrected.laz").point_count == n
        states.append("complete" if folder.exists() else "absent")
    for name in SUMMARY_FILES:
        if (out / name).exists() and name.endswith(".json"):
            json.loads((out / name).read_text())
    return "+".join(states)


def _moments(duration_s: float, n: int) -> np.ndarray:
    # Spread over the run and a little beyond it: stopped after the folder was renamed into place too.
    return np.linspace(0.3, 1.1 * duration_s + 0.3, n)


def _inject(run_once, check, duration_s: float, tmp_path: Path, n: int = MOMENTS) -> dict[str, int]:
    rng = np.random.default_rng(16)
    moments = _moments(duration_s, n)
    signals = rng.choice(len(SIGNALS), n)

    def one(k: int) -> str:
        out = tmp_path / f"out{k}"
        code, err = run_once(out, float(moments[k]), SIGNALS[signals[k]])
        assert "Traceback" not in err, err
        if code in (130, 143) and SIGNALS[signals[k]] != signal.SIGKILL:
            assert err.strip().splitlines()[-1].startswith(("interrupted: ", "terminated: ")), err
        return check(out)

    with ThreadPoolExecutor(max_workers=2) as pool:
        states = list(pool.map(one, range(n)))
    return {s: states.count(s) for s in set(states)}


@pytest.fixture(scope="module")
def survey(small_scene_file, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fault_survey") / "survey"
    code, err = _run(["simulate", str(out), "--scene", str(small_scene_file), "--seed", "2"])
    assert code == 0, err
    return out


@pytest.mark.slow
def test_correct_stopped_at_random_moments_leaves_its_folder_absent_or_complete(survey, tmp_path):
    laz, traj = survey / "survey.laz", survey / "trajectory.csv"
    before = _sha(laz), _sha(traj)
    points = read_las_info(laz).point_count

    def run_once(out: Path, at: float | None = None, sig: int = signal.SIGTERM) -> tuple[int, str]:
        return _run(["correct", str(laz), "-t", str(traj), "-o", str(out)], at, sig)

    start = time.monotonic()
    code, err = run_once(tmp_path / "whole")
    assert code == 0, err
    assert _check_correct(tmp_path / "whole", points) == "complete"
    states = _inject(run_once, lambda out: _check_correct(out, points), time.monotonic() - start, tmp_path)
    assert set(states) <= {"absent", "complete"} and states.get("absent", 0) > 0, states
    assert (_sha(laz), _sha(traj)) == before


@pytest.mark.slow
def test_simulate_stopped_at_random_moments_leaves_its_folder_absent_or_complete(small_scene_file, tmp_path):
    def run_once(out: Path, at: float | None = None, sig: int = signal.SIGTERM) -> tuple[int, str]:
        return _run(["simulate", str(out), "--scene", str(small_scene_file), "--seed", "4"], at, sig)

    start = time.monotonic()
    code, err = run_once(tmp_path / "whole")
    assert code == 0, err
    states = _inject(run_once, _check_simulate, time.monotonic() - start, tmp_path)
    assert set(states) <= {"absent", "complete"} and states.get("absent", 0) > 0, states


@pytest.mark.slow
def test_batch_stopped_at_random_moments_leaves_each_survey_absent_or_complete(survey, tmp_path):
    campaign = tmp_path / "campaign"
    for name in ("a", "b"):
        (campaign / name).mkdir(parents=True)
        for f in ("survey.laz", "trajectory.csv"):
            shutil.copy(survey / f, campaign / name / f)
    points = {name: read_las_info(campaign / name / "survey.laz").point_count for name in ("a", "b")}

    def run_once(out: Path, at: float | None = None, sig: int = signal.SIGTERM) -> tuple[int, str]:
        return _run(["batch", str(campaign), "--out", str(out)], at, sig)

    start = time.monotonic()
    code, err = run_once(tmp_path / "whole")
    assert code == 0, err
    assert _check_batch(tmp_path / "whole", points) == "complete+complete"
    states = _inject(
        run_once, lambda out: _check_batch(out, points), time.monotonic() - start, tmp_path, n=BATCH_MOMENTS
    )
    assert all(set(s.split("+")) <= {"absent", "complete"} for s in states), states
