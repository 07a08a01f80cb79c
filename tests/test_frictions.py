"""What a new user trips over (issue 16): help text, messages, rounding, progress."""

from __future__ import annotations

import math
import re
import time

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
