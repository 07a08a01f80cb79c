"""What a new user trips over (issue 16): help text, messages, rounding, progress, the README's snippets,
warnings of the libraries."""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

import forestslam
from forestslam.cli import main
from forestslam.errors import ConfigError
from forestslam.simulate import load_scene
from forestslam.simulate.survey import scene_for_duration

COMMANDS = ["simulate", "scenes", "summary", "stems", "correct", "report", "batch"]


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_lists_the_exit_codes_in_its_help(command, capsys):
    assert main([command, "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    for code in ("0 success", "2 bad input", "3 nothing to correct", "130 interrupted", "143 terminated"):
        assert code in text, f"{command} --help lacks {code!r}"


@pytest.mark.parametrize("duration_s", [3.0, 60.0])
def test_the_shortest_duration_asked_for_is_enough(duration_s):
    scene = load_scene("sparse_pine")
    with pytest.raises(ConfigError, match=r"at least (\d+) s") as info:
        scene_for_duration(scene, duration_s)
    asked = int(re.search(r"at least (\d+) s", str(info.value)).group(1))
    scene_for_duration(scene, asked)  # what the message asks for is accepted
    with pytest.raises(ConfigError):
        scene_for_duration(scene, math.floor(asked) - 1.0)


def test_without_a_terminal_progress_is_a_plain_line_every_few_seconds_and_at_the_end():
    import io

    from forestslam.cli.progress import PLAIN_EVERY_S, Stage, StagedProgress

    now = [0.0]
    out = io.StringIO()  # not a terminal
    shown = StagedProgress(
        {"ground": Stage("ground (pass 1/3)"), "optimize": Stage("pose graph", "rounds")},
        stream=out,
        clock=lambda: now[0],
    )
    for k in range(1, 11):  # 10 chunks of 0.3 M points, one a second
        now[0] = float(k)
        shown("ground", k * 300_000, 3_000_000)
    shown("optimize", 1, 2)
    now[0] = 12.0
    shown("optimize", 2, 2)
    lines = out.getvalue().splitlines()
    assert lines == [
        f"ground (pass 1/3): 60 % (1.8 M of 3.0 M points), {PLAIN_EVERY_S:.0f} s",
        "ground (pass 1/3): 100 % (3.0 M of 3.0 M points), 9 s",
        "pose graph: 100 % (2 of 2 rounds), 2 s",
    ]


# --- 16.13: progress moves within a stage, and "done in" counts the report -----------------------------
POINT_STAGES = ("ground", "slices", "reproject")


def _largest_jumps(events: list[tuple[float, str, float, float]]) -> dict[str, float]:
    """Per stage, the largest step of its bar as a share of the whole (from 0: the stage's first report)."""
    jumps: dict[str, float] = {}
    last: dict[str, float] = {}
    for _, stage, done, total in events:
        share = done / total
        jumps[stage] = max(jumps.get(stage, 0.0), share - last.get(stage, 0.0))
        last[stage] = share
    return jumps


@pytest.mark.slow
def test_progress_moves_in_small_steps_within_every_stage_and_done_in_counts_the_report(
    saved_survey, tmp_path, monkeypatch
):
    from forestslam.report.figures import RenderUnavailable

    def no_3d(*args, **kwargs):  # the 3D view takes seconds and is not what this test is about
        raise RenderUnavailable("left out by the test")

    monkeypatch.setattr("forestslam.report.figures.slice_3d_png", no_3d)
    root = saved_survey("batch", 1)  # ~0.36 M points: less than one 2 M-point chunk
    events: list[tuple[float, str, float, float]] = []
    result = forestslam.correct(
        root / "survey.laz",
        root / "trajectory.csv",
        tmp_path / "out",
        progress=lambda stage, done, total: events.append((time.perf_counter(), stage, done, total)),
        reference=root / "reference_stems.csv",
        truth_trajectory=root / "truth_trajectory.csv",
    )
    stages = list(dict.fromkeys(e[1] for e in events))
    assert stages == ["ground", "slices", "stems", "optimize", "reproject", "report"]
    assert result.frontend.points < forestslam.Config().io.chunk_points
    for stage in stages:
        mine = [e for e in events if e[1] == stage]
        assert mine[0][2] == 0 and mine[-1][2] == mine[-1][3], (stage, mine[0], mine[-1])  # 0 first, whole last
    jumps = _largest_jumps(events)
    # The pose graph counts rounds (two here); every other stage moves by a quarter at most.
    assert {s: j for s, j in jumps.items() if s != "optimize" and j > 0.25} == {}, jumps
    assert max(jumps[s] for s in POINT_STAGES) <= 1 / 7  # >= 7 blocks of 50 000 points
    done_in = next(line for line in result.summary().lines("survey.laz", None) if "done in" in line)
    shown_s = float(re.search(r"done in ([\d.]+) s", done_in).group(1))
    assert shown_s + 0.05 >= events[-1][0] - events[0][0]  # from the first stage to the report's end
    assert result.timings_s["report"] > 0 and result.timings_s["total"] >= result.timings_s["report"]


# --- 16.16: the README's run_batch snippet runs as a script; the README names sample_clouds/README.md ----
README = Path(__file__).parents[1] / "README.md"


def _python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def _child_env() -> dict[str, str]:
    """This process's environment, with this forestslam first on the child's path."""
    here = str(Path(forestslam.__file__).parents[1])
    return {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH")) if p)}


@pytest.mark.slow
def test_the_readme_batch_snippet_runs_when_saved_as_a_script(saved_survey, tmp_path):
    (snippet,) = [b for b in _python_blocks(README.read_text(encoding="utf-8")) if "run_batch(" in b]
    root = saved_survey("batch", 1)
    (tmp_path / "campaign").mkdir()
    (tmp_path / "campaign" / "manifest.csv").write_text(
        f"name,survey,trajectory\ns1,{root / 'survey.laz'},{root / 'trajectory.csv'}\n"
    )
    (tmp_path / "batch_script.py").write_text(snippet)  # its paths are relative: run it from tmp_path
    done = subprocess.run(
        [sys.executable, "batch_script.py"], cwd=tmp_path, env=_child_env(), capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "1 survey: 1 ok, 0 failed" in done.stdout, done.stdout
    assert (tmp_path / "campaign" / "corrected" / "s1" / "corrected.laz").is_file()


@pytest.mark.parametrize(
    "present, absent",
    [
        ("`sample_clouds/README.md`", "its README"),
        ('if __name__ == "__main__":', None),
    ],
)
def test_the_readme_says_what_it_means(present, absent):
    text = README.read_text(encoding="utf-8")
    assert present in text
    assert absent is None or absent not in text


# --- 16.18: no NumbaWarning from simulate, even beside a TBB too old for numba --------------------------
# The child makes numba believe it found TBB 2021.5 (interface 12050), as on the machine of the report:
# numba then warns as soon as it tries TBB. The second row shows that it would.
_OLD_TBB_CHILD = """
import sys, warnings
from numba.core import errors
from numba.np.ufunc import parallel

def old_tbb():  # numba's own check, on a TBB older than 2021 update 6
    warnings.warn(errors.NumbaWarning("The TBB threading layer requires TBB version 2021 update 6 or later i.e., "
                                      "TBB_INTERFACE_VERSION >= 12060. Found TBB_INTERFACE_VERSION = 12050."))
    raise ImportError("Problem with TBB")

parallel._check_tbb_version_compatible = old_tbb
from forestslam.cli import main
sys.exit(main())
"""


@pytest.mark.slow
@pytest.mark.parametrize(
    "priority, warns",
    [(None, False), ("tbb omp workqueue", True)],
    ids=["forestslam's threading layers", "numba's own order, TBB first"],
)
def test_simulate_prints_no_numba_warning(tmp_path, small_scene_file, priority, warns):
    env = {k: v for k, v in _child_env().items() if k != "NUMBA_THREADING_LAYER_PRIORITY"}
    if priority is not None:
        env["NUMBA_THREADING_LAYER_PRIORITY"] = priority
    command = ["simulate", str(tmp_path / "s"), "--scene", str(small_scene_file)]
    done = subprocess.run(
        [sys.executable, "-c", _OLD_TBB_CHILD, *command],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert ("NumbaWarning" in done.stderr) == warns, done.stderr[-3000:]
