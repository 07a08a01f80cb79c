"""End to end on a small simulated survey: the correction pulls double stems together, against truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

import forestslam
from forestslam.errors import NothingToCorrectError
from forestslam.geometry.pose import reproject_points
from forestslam.io.las_header import read_las_info
from forestslam.io.las_read import read_points
from forestslam.io.trajectory import read_trajectory
from forestslam.outputs import OUTPUT_FILES
from forestslam.pipeline import correct
from forestslam.simulate import stem_passes
from forestslam.simulate.forest import stem_surface_residual_m


@pytest.fixture(scope="module")
def corrected(simulated, saved_survey, tmp_path_factory):
    survey, root = simulated("small", 5), saved_survey("small", 5)
    out = tmp_path_factory.mktemp("correct_out")
    result = correct(root / "survey.laz", root / "trajectory.csv", out)
    return survey, result, root, out


def test_outputs_are_complete(corrected):
    survey, result, root, out = corrected
    assert sorted(p.name for p in out.iterdir()) == sorted(OUTPUT_FILES)
    report = json.loads((out / "report.json").read_text())
    assert report["rounds"] and report["rounds"][-1]["association"]["landmarks"] > 0
    assert (out / "stems.csv").read_text().splitlines()[0].startswith("id,x,y,z,dbh")
    assert (out / "trajectory_corrected.csv").read_text().splitlines()[0] == "time,x,y,z,roll,pitch,yaw"
    # The TUM copy holds the same poses (evo_ape tum truth.tum trajectory_corrected.tum).
    csv = read_trajectory(out / "trajectory_corrected.csv")
    tum = read_trajectory(out / "trajectory_corrected.tum", origin_m=csv.origin_m)
    np.testing.assert_allclose(tum.time_s, csv.time_s, atol=1e-6)
    np.testing.assert_allclose(tum.xyz_m, csv.xyz_m, atol=1e-6)
    assert np.degrees((tum.rotations.inv() * csv.rotations).magnitude()).max() < 1e-5


def test_corrected_cloud_differs_only_in_xyz(corrected):
    survey, result, root, out = corrected
    a, b = read_las_info(root / "survey.laz"), read_las_info(out / "corrected.laz")
    assert (a.point_count, a.point_format_id, a.version, a.crs_wkt) == (
        b.point_count,
        b.point_format_id,
        b.version,
        b.crs_wkt,
    )
    pa = read_points(root / "survey.laz", fields=("intensity", "truth_class"))
    pb = read_points(out / "corrected.laz", origin_m=a.default_origin(), fields=("intensity", "truth_class"))
    np.testing.assert_array_equal(pa.gps_time_s, pb.gps_time_s)
    np.testing.assert_array_equal(pa.fields["intensity"], pb.fields["intensity"])
    expected = reproject_points(pa.xyz_m, pa.gps_time_s, result.input_trajectory, result.corrected_trajectory)
    np.testing.assert_allclose(pb.xyz_m, expected, atol=1e-3)


def test_double_stems_become_one_circle(corrected):
    survey, result, root, out = corrected
    shift = result.frontend.origin_m - survey.origin_m
    trees: dict[int, list] = {}
    for tree, idx in stem_passes(survey):
        trees.setdefault(tree, []).append(idx)
    multi = [(t, np.concatenate(v)) for t, v in trees.items() if len(v) >= 2]
    idx = np.concatenate([i for _, i in multi])
    tree_of = np.concatenate([np.full(len(i), t) for t, i in multi])
    p_cor = (
        reproject_points(
            survey.xyz_m[idx] - shift, survey.gps_time_s[idx], result.input_trajectory, result.corrected_trajectory
        )
        + shift
    )

    def rms(p):
        return np.sqrt(np.mean(stem_surface_residual_m(survey.stand, tree_of, p) ** 2))

    before, after, truth = rms(survey.xyz_m[idx]), rms(p_cor), rms(survey.true_xyz_m(idx))
    assert after < 0.5 * before
    assert after < 0.06
    assert truth < 0.01


def test_correction_reduces_trajectory_error_in_the_stand(corrected):
    survey, result, root, out = corrected
    shift = result.frontend.origin_m - survey.origin_m
    xyz = survey.truth.xyz_m
    p = survey.scene.plot
    inside = (xyz[:, 0] >= 0) & (xyz[:, 0] <= p.size_x_m) & (xyz[:, 1] >= 0) & (xyz[:, 1] <= p.size_y_m)
    truth = xyz - shift
    e_in = np.hypot(*(result.input_trajectory.xyz_m - truth)[inside, :2].T)
    e_out = np.hypot(*(result.corrected_trajectory.xyz_m - truth)[inside, :2].T)
    assert np.sqrt(np.mean(e_out**2)) < np.sqrt(np.mean(e_in**2))
    step = np.linalg.norm(np.diff(result.corrected_trajectory.xyz_m - result.input_trajectory.xyz_m, axis=0), axis=1)
    assert step.max() < 0.01  # smooth at 200 Hz


def test_survey_without_revisits_is_refused(saved_survey):
    root = saved_survey("small_one_lane", 2)
    with pytest.raises(NothingToCorrectError, match="two passes"):
        correct(root / "survey.laz", root / "trajectory.csv", None)


def test_verdict_names_unconstrained_stretches_and_corrections_beyond_the_reported_sigma():
    from forestslam.backend.verdict import correction_verdict
    from forestslam.geometry.pose import Trajectory

    t = np.arange(0, 100, 0.005)
    xyz = np.column_stack([t, np.zeros_like(t), np.zeros_like(t)])
    rpy = np.zeros((len(t), 3))
    sigma = np.column_stack([np.full_like(t, 0.1)] * 3)
    source = Trajectory.from_rpy(t, xyz, rpy, sigma_xyz_m=sigma, sigma_rpy_deg=np.full((len(t), 3), 0.1))
    moved = xyz.copy()
    moved[(t > 20) & (t < 30), 1] += 0.5  # 0.5 m against a 0.1 m 1-sigma: 5x
    moved[(t >= 30) & (t < 40), 1] += 0.05
    target = Trajectory.from_rpy(t, moved, rpy)
    used = np.concatenate([np.arange(0, 40, 2.0), [70.0]])  # stems until 38 s, then one at 70 s
    v = correction_verdict(source, target, used)
    assert v["constrained_fraction"] == pytest.approx(0.53, abs=0.01)  # 0-43 s and 65-75 s
    assert v["unconstrained_stretches_s"] == [[43.0, 65.0], [75.0, 100.0]]
    assert len(v["beyond_3_sigma_stretches_s"]) == 1
    start, end = v["beyond_3_sigma_stretches_s"][0]
    assert start == pytest.approx(20.0, abs=0.01) and end == pytest.approx(30.0, abs=0.01)
    assert any("exceeds 3x" in line for line in v["summary"])
    # A 0.1 m 1-sigma throughout: nothing open-sky holds the stand in place, and the verdict says so.
    assert v["absolute_reference"]["open_sky_before_s"] == 0 and v["absolute_reference"]["open_sky_after_s"] == 0
    assert any("no open-sky GNSS" in line for line in v["summary"])


def test_verdict_counts_the_open_sky_gnss_that_holds_the_stand():
    from forestslam.backend.verdict import correction_verdict
    from forestslam.geometry.pose import Trajectory

    t = np.arange(0, 100, 0.005)
    xyz = np.column_stack([t, np.zeros_like(t), np.zeros_like(t)])
    rpy = np.zeros((len(t), 3))
    s = np.where((t < 20) | (t >= 90), 0.02, 0.3)  # open road 0-20 s and 90-100 s, canopy between
    source = Trajectory.from_rpy(
        t, xyz, rpy, sigma_xyz_m=np.column_stack([s, s, s]), sigma_rpy_deg=np.full((len(t), 3), 0.1)
    )
    a = correction_verdict(source, source, np.arange(30, 80, 2.0))["absolute_reference"]
    assert a["open_sky_before_s"] == pytest.approx(20.0, abs=0.01)
    assert a["open_sky_after_s"] == pytest.approx(10.0, abs=0.01)
    assert a["median_sigma_among_stems_m"] == pytest.approx(0.3)
    assert "held by 20 s of open-sky GNSS before the stems and 10 s after" in a["summary"]
    # Open sky at both ends of a 100 m line: no stand pose is more than ~35 m from it (stand 30-80 m).
    assert a["stand_reach_from_open_sky_m"] == pytest.approx(35.0, abs=0.1)
    assert a["far_end_move_per_0_1_deg_heading_m"] == pytest.approx(35.0 * np.radians(0.1), abs=1e-3)
    assert "orientation" in a  # 35 m > 30 m: the far end is worth a word


def test_verdict_warns_when_open_sky_holds_only_one_end_of_the_stand():
    from forestslam.backend.verdict import correction_verdict
    from forestslam.geometry.pose import Trajectory

    t = np.arange(0, 100, 0.005)
    xyz = np.column_stack([t, np.zeros_like(t), np.zeros_like(t)])
    s = np.where(t < 20, 0.02, 0.3)  # open road 0-20 s only, then 80 m into the canopy
    source = Trajectory.from_rpy(
        t, xyz, np.zeros((len(t), 3)), sigma_xyz_m=np.column_stack([s, s, s]), sigma_rpy_deg=np.full((len(t), 3), 0.1)
    )
    a = correction_verdict(source, source, np.arange(30, 100, 2.0))["absolute_reference"]
    assert a["stand_reach_from_open_sky_m"] == pytest.approx(78.0, abs=0.1)  # last stem pose 98 m, open to 20 m
    assert "reaches 78 m from the nearest open-sky fix" in a["orientation"]
    assert "0.1 deg = 14 cm there" in a["orientation"]


def test_a_full_disk_is_found_before_the_long_stages(corrected, tmp_path, monkeypatch):
    import shutil
    from collections import namedtuple

    from forestslam.errors import OutputError

    _, _, root, _ = corrected
    out = tmp_path / "out"
    out.mkdir()
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(10 << 30, 10 << 30, 1 << 20))
    started = []
    monkeypatch.setattr("forestslam.frontend.run.run_frontend", lambda *a, **k: started.append(1))
    with pytest.raises(OutputError, match="MB free, but the outputs need about"):
        correct(root / "survey.laz", root / "trajectory.csv", out)
    assert not started and list(out.iterdir()) == []


def test_the_thinned_rounds_find_the_same_correction_as_every_sample(corrected):
    """graph.coarse_rate_hz solves the rounds on a 10 Hz chain first: the final trajectory must be the one
    a solve on every 200 Hz sample throughout finds."""
    from forestslam.config import Config, GraphConfig

    _, result, root, _ = corrected
    every = Config(graph=GraphConfig(coarse_rate_hz=0.0))
    full = correct(root / "survey.laz", root / "trajectory.csv", None, every)
    assert result.report()["rounds"][0]["graph"]["poses"] < len(result.corrected_trajectory) / 10
    assert full.report()["rounds"][0]["graph"]["poses"] == len(full.corrected_trajectory)
    d = np.linalg.norm(full.corrected_trajectory.xyz_m - result.corrected_trajectory.xyz_m, axis=1)
    assert d.max() < 1e-4  # measured: 9 µm


def _fails(message):
    raise ValueError(message)


def test_work_beside_the_cloud_rewrite_returns_its_value_or_its_error():
    import os

    from forestslam.pipeline import _beside

    with _beside(os.getpid) as wait:
        pid, seconds = wait()
    assert pid != os.getpid() and seconds >= 0  # it ran in another process
    with pytest.raises(ValueError, match="bad slice"):
        with _beside(_fails, "bad slice") as wait:
            wait()


def test_work_beside_is_stopped_when_the_caller_fails_first():
    import time

    from forestslam.pipeline import _beside

    with pytest.raises(KeyboardInterrupt):
        with _beside(time.sleep, 30):
            raise KeyboardInterrupt
    # Nothing of it is left running (the context kills and reaps it).
    import multiprocessing as mp

    assert not [p for p in mp.active_children() if p.is_alive()]


@pytest.mark.slow
def test_a_trajectory_covering_part_of_the_cloud_corrects_that_part_and_says_so(saved_survey, tmp_path):
    root = saved_survey("small", 5)
    lines = (root / "trajectory.csv").read_text().splitlines()
    header, rows = lines[0], lines[1:]
    cut = tmp_path / "first_two_thirds.csv"
    cut.write_text("\n".join([header, *rows[: 2 * len(rows) // 3]]) + "\n")
    out = tmp_path / "out"
    result = forestslam.correct(root / "survey.laz", cut, out)
    notes = json.loads((out / "report.json").read_text())["input_checks"]["notes"]
    assert any("were left out; the overlapping part is corrected" in n for n in notes), notes
    assert any("lie outside the trajectory span" in n for n in notes), notes
    t1 = result.input_trajectory.span_s[1]
    obs = result.frontend.observations
    assert len(obs) > 0 and obs.t_end_s.max() <= t1
    a, b = (
        read_points(root / "survey.laz"),
        read_points(out / "corrected.laz", origin_m=read_las_info(root / "survey.laz").default_origin()),
    )
    after = a.gps_time_s > t1 + 1e-6
    assert after.any() and a.xyz_m.shape == b.xyz_m.shape
    np.testing.assert_allclose(b.xyz_m[after], a.xyz_m[after], atol=1e-3)  # outside the span: left where they are
