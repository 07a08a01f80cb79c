"""What a new user trips over (issue 16): help text, messages, rounding."""

from __future__ import annotations

import math
import re

import pytest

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
