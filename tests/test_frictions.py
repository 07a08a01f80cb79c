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
