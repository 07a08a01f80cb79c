"""The command line: exit codes, one-line messages, outputs only when complete, inputs untouched."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from forestslam.cli import main

TINY_SCENE = """
name = "tiny_cli"
[plot]
size_x_m = 12.0
size_y_m = 10.0
[platform]
lane_count = 1
road_length_m = 4.0
[scanner]
angular_step_deg = 2.0
max_range_m = 20.0
[output]
trajectory_time_base = "week_seconds"
"""


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def tiny_survey(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    scene = root / "tiny.toml"
    scene.write_text(TINY_SCENE)
    out = root / "survey"
    assert main(["simulate", str(out), "--scene", str(scene), "--seed", "3"]) == 0
    return out


def test_simulate_writes_every_file(tiny_survey):
    names = sorted(p.name for p in tiny_survey.iterdir())
    assert names == sorted(
        [
            "survey.laz",
            "trajectory.csv",
            "trajectory_sbet.out",
            "smrmsg.out",
            "truth_trajectory.csv",
            "reference_stems.csv",
            "scene.json",
        ]
    )


def test_summary_names_the_time_base_mismatch(tiny_survey, capsys):
    # The scene wrote its trajectory in GPS week seconds while the cloud is in adjusted standard time.
    laz, traj = tiny_survey / "survey.laz", tiny_survey / "trajectory.csv"
    before = sha(laz), sha(traj)
    code = main(["summary", str(laz), "--trajectory", str(traj)])
    err = capsys.readouterr().err
    assert code == 2
    assert "week seconds" in err and "adjusted standard" in err
    assert "Traceback" not in err
    assert (sha(laz), sha(traj)) == before


def offset_config(survey_dir: Path, tmp_path: Path) -> Path:
    """A config whose io.time_offset_s turns the trajectory's week seconds into adjusted standard time."""
    import json

    week = json.loads((survey_dir / "scene.json").read_text())["time_base"]["gps_week"]
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(f"[io]\ntime_offset_s = {week * 604800 - 1e9}\n")
    return cfg


def test_summary_with_offset_config_succeeds(tiny_survey, tmp_path, capsys):
    import json

    cfg = offset_config(tiny_survey, tmp_path)
    out = tmp_path / "report"
    code = main(
        [
            "summary",
            str(tiny_survey / "survey.laz"),
            "--trajectory",
            str(tiny_survey / "trajectory.csv"),
            "--config",
            str(cfg),
            "--out",
            str(out),
        ]
    )
    assert code == 0, capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["survey"]["points_outside_trajectory"] == 0 and summary["overlap"]["cloud_fraction_covered"] == 1
    assert "100.0 %" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, code, words",
    [
        (["simulate", "{tmp}/x", "--scene", "no_such_scene"], 2, "unknown scene 'no_such_scene'"),
        (["summary", "{tmp}/missing.laz", "--trajectory", "{tmp}/t.csv"], 2, "missing.laz"),
        (["summary"], 2, "Missing argument"),
        (["frobnicate"], 2, "No such command"),
    ],
)
def test_bad_invocations_exit_with_a_message(argv, code, words, tmp_path, capsys):
    argv = [a.format(tmp=tmp_path) for a in argv]
    assert main(argv) == code
    captured = capsys.readouterr()
    assert words in captured.err + captured.out
    assert "Traceback" not in captured.err


def test_non_empty_output_folder_is_refused(tmp_path, capsys):
    (tmp_path / "keep.txt").write_text("field notes")
    assert main(["simulate", str(tmp_path), "--scene", "sample"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert (tmp_path / "keep.txt").read_text() == "field notes"


def test_help_is_instant_and_lists_commands(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for command in ("simulate", "summary", "scenes"):
        assert command in out


def test_correct_on_a_survey_without_revisits_exits_3(tiny_survey, tmp_path, capsys):
    cfg = offset_config(tiny_survey, tmp_path)
    out = tmp_path / "fixed"
    code = main(
        [
            "correct",
            str(tiny_survey / "survey.laz"),
            "--trajectory",
            str(tiny_survey / "trajectory.csv"),
            "--config",
            str(cfg),
            "--out",
            str(out),
        ]
    )
    err = capsys.readouterr().err
    assert code == 3, err
    assert "nothing" in err and "Traceback" not in err
    assert not (out / "corrected.laz").exists()


def test_failed_correct_leaves_no_output_folder_it_created(tmp_path, capsys):
    bad = tmp_path / "missing.laz"
    traj = tmp_path / "t.csv"
    traj.write_text("time,x,y,z,roll,pitch,yaw\n0,0,0,0,0,0,0\n1,1,0,0,0,0,0\n")
    out = tmp_path / "fixed"
    code = main(["correct", str(bad), "--trajectory", str(traj), "--out", str(out)])
    assert code == 2
    assert "missing.laz" in capsys.readouterr().err
    assert not out.exists()


def test_simulate_too_short_a_duration_is_a_clear_error_before_any_folder(tmp_path, capsys):
    out = tmp_path / "short"
    assert main(["simulate", str(out), "--scene", "sample", "--duration", "20"]) == 2
    err = capsys.readouterr().err
    assert "too short" in err and "--duration of at least" in err and "Traceback" not in err
    assert not out.exists()


def test_summary_describes_a_cloud_alone_with_the_same_checks_as_correct(tiny_survey, tmp_path, capsys):
    import json

    out = tmp_path / "cloud_only"
    assert main(["summary", str(tiny_survey / "survey.laz"), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "survey.laz:" in text and "points, LAS 1.4" in text and "no trajectory given" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["survey"]["points"] > 0 and "trajectory" not in summary
    # An existing summary.json is kept unless --overwrite (as every other command does).
    assert main(["summary", str(tiny_survey / "survey.laz"), "--out", str(out)]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err
    assert main(["summary", str(tiny_survey / "survey.laz"), "--out", str(out), "--overwrite"]) == 0
    # A broken cloud fails summary as it fails correct: the header check is the same one.
    broken = tmp_path / "broken.laz"
    broken.write_bytes((tiny_survey / "survey.laz").read_bytes()[:5000])
    assert main(["summary", str(broken)]) == 2
