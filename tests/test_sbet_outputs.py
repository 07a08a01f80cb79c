"""The corrected trajectory out as SBET and KITTI, the simulator's SBET pair, and the SBET heights checked
against the cloud's ground (issue 17, items 3, 4 and the geoid warning of item 2).

The truths: a corrected SBET read again is the corrected trajectory (1 mm, 1e-6°) and keeps the input's
other fields; its velocities are the motion of its own latitudes and longitudes, turned into the wander
frame as the reader reads them; KITTI poses parse back to the trajectory; a simulated survey corrected
through its SBET pair gives the CSV run's trajectory; an SBET 18 m too high warns once with the height it
found.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from forestslam.errors import ConfigError
from forestslam.frontend.ground import GroundModel
from forestslam.geometry.pose import Trajectory
from forestslam.io.kitti import write_kitti
from forestslam.io.las_header import read_las_info
from forestslam.io.sbet import SBET_FIELDS, SbetRecords, looks_like_sbet, read_sbet, read_smrmsg, write_sbet
from forestslam.io.sbet_trajectory import (
    GeodeticFrame,
    corrected_sbet,
    read_sbet_trajectory,
    sbet_to_trajectory,
    trajectory_to_sbet,
)
from forestslam.io.trajectory import read_trajectory
from forestslam.outputs import OUTPUT_FILES, trajectory_formats
from forestslam.validation import sbet_height_note

CRS = "EPSG:3067"
X0, Y0 = 385_000.0, 6_790_000.0
GRS80_A, GRS80_F = 6_378_137.0, 1 / 298.257222101


def _drive(n: int = 6000, rate_hz: float = 200.0) -> Trajectory:
    """30 s at 200 Hz near (X0, Y0): a curving drive at about 1.5 m/s over a rolling road, smooth attitude."""
    t = 345_600.0 + np.arange(n) / rate_hz
    s = (t - t[0]) / (t[-1] - t[0])
    xyz = np.column_stack([30.0 * np.sin(1.5 * s), 40.0 * s, 131.0 + 1.5 * np.sin(4.0 * s)])
    rpy = np.column_stack([3.0 * np.sin(7.0 * s), -2.0 * np.cos(5.0 * s), 80.0 - 60.0 * s])
    origin = np.array([X0 - 50.0, Y0 - 50.0, 100.0])
    return Trajectory.from_rpy(t, xyz + [X0, Y0, 0.0] - origin, rpy, origin_m=origin)


def _angles_deg(a: Rotation, b: Rotation) -> np.ndarray:
    return np.degrees((a * b.inv()).magnitude())


def _input_sbet(frame: GeodeticFrame) -> SbetRecords:
    """An SBET as POSPac might give it: a wander angle that turns over the run, and body accelerations and
    angular rates of their own (to be kept)."""
    plain = trajectory_to_sbet(_drive(), frame.crs, geoid_offset_m=frame.geoid_offset_m)
    n = len(plain)
    columns = {name: getattr(plain, name) for name in SBET_FIELDS}
    columns["wander_angle_rad"] = np.linspace(-0.6, 0.9, n)
    for k, name in enumerate(SBET_FIELDS[11:]):
        columns[name] = 0.01 * (k + 1) * np.cos(np.linspace(0.0, 3.0 + k, n))
    return SbetRecords(**columns, source="input_sbet.out")


def _corrected(trajectory: Trajectory) -> Trajectory:
    """What a correction does to a trajectory: a smooth shift of decimetres and a turn of a fraction of a degree."""
    s = np.linspace(0.0, 1.0, len(trajectory))
    shift = np.column_stack([0.3 * np.sin(2.0 * s), -0.2 * s, 0.05 * np.cos(3.0 * s)])
    turn = Rotation.from_euler("z", 0.2 * np.sin(3.0 * s)[:, None], degrees=True)
    return trajectory.with_poses(trajectory.xyz_m + shift, (turn * trajectory.rotations).as_quat())


def _true_velocities(records: SbetRecords) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """North, east, down velocities of the records' own latitudes, longitudes and heights (GRS 80 radii of
    curvature, central differences): computed here without the project's map frame."""
    e2 = GRS80_F * (2 - GRS80_F)
    lat, h = records.latitude_rad, records.height_m
    w = np.sqrt(1 - e2 * np.sin(lat) ** 2)
    meridian, prime = GRS80_A * (1 - e2) / w**3, GRS80_A / w
    t = records.time_s
    north = (meridian + h) * np.gradient(records.latitude_rad, t)
    east = (prime + h) * np.cos(lat) * np.gradient(records.longitude_rad, t)
    return north, east, -np.gradient(h, t)


# --- the corrected SBET ---------------------------------------------------------------------------------------
def test_corrected_sbet_reads_back_as_the_corrected_trajectory_and_keeps_the_other_fields(tmp_path):
    """Item 3: SBET -> Trajectory -> (corrected) -> SBET -> read again: <= 1 mm, <= 1e-6°, heights undoing the
    same geoid offset, the input's wander angle, accelerations and angular rates kept."""
    frame = GeodeticFrame(CRS, geoid_offset_m=17.9)
    template = _input_sbet(frame)
    trajectory = sbet_to_trajectory(template, None, CRS, geoid_offset_m=17.9, time_offset_s=-3.0)
    fixed = _corrected(trajectory)
    written = write_sbet(tmp_path / "corrected_sbet.out", corrected_sbet(fixed, frame, template, time_offset_s=-3.0))
    back = read_sbet_trajectory(written, CRS, origin_m=fixed.origin_m, geoid_offset_m=17.9, time_offset_s=-3.0)
    records = read_sbet(written)
    position_error_m = np.abs(back.xyz_m - fixed.xyz_m).max()
    angle_error_deg = _angles_deg(back.rotations, fixed.rotations).max()
    assert position_error_m <= 1e-3 and angle_error_deg <= 1e-6, (position_error_m, angle_error_deg)
    np.testing.assert_array_equal(records.time_s, template.time_s)
    for name in SBET_FIELDS[10:]:
        np.testing.assert_array_equal(getattr(records, name), getattr(template, name), err_msg=name)
    np.testing.assert_allclose(records.height_m, fixed.xyz_m[:, 2] + fixed.origin_m[2] + 17.9, atol=1e-9)
    # The correction moved it: the positions differ from the input's by up to 0.3 m.
    assert np.abs(records.latitude_rad - template.latitude_rad).max() * GRS80_A > 0.1


def test_corrected_sbet_velocities_are_the_motion_of_its_positions_in_the_wander_frame():
    """Velocities come from the corrected positions (central differences), turned into the template's wander
    frame exactly as the reader reads it: north = vx·cos α − vy·sin α, east = vx·sin α + vy·cos α, down = vz."""
    frame = GeodeticFrame(CRS)
    template = _input_sbet(frame)
    fixed = _corrected(sbet_to_trajectory(template, None, CRS))
    records = corrected_sbet(fixed, frame, template)
    alpha = records.wander_angle_rad
    vx, vy = records.velocity_x_mps, records.velocity_y_mps
    north, east, down = _true_velocities(records)
    inside = slice(1, -1)  # the ends are one-sided differences
    np.testing.assert_allclose((vx * np.cos(alpha) - vy * np.sin(alpha))[inside], north[inside], atol=2e-3)
    np.testing.assert_allclose((vx * np.sin(alpha) + vy * np.cos(alpha))[inside], east[inside], atol=2e-3)
    np.testing.assert_allclose(records.velocity_z_mps[inside], down[inside], atol=1e-6)
    assert np.hypot(north, east).mean() > 1.0  # a moving platform, not zeros compared with zeros
    # The wander angle matters: read as if it were 0, the same numbers point elsewhere by up to 0.9 rad.
    assert np.abs(vx - north).max() > 0.5


# --- KITTI and the formats -----------------------------------------------------------------------------------
def test_kitti_poses_parse_back_to_the_trajectory(tmp_path):
    """12 numbers a line, one space apart, no trailing space (evo's reader refuses one); [R | t] row-major in
    local metres; the times one a line beside."""
    trajectory = _corrected(_drive(n=400))
    poses, times = write_kitti(tmp_path / "k.txt", tmp_path / "k_times.txt", trajectory)
    lines = poses.read_text().splitlines()
    assert len(lines) == 400 and all(len(line.split(" ")) == 12 and not line.endswith(" ") for line in lines)
    table = np.loadtxt(poses).reshape(-1, 3, 4)
    np.testing.assert_allclose(table[:, :, 3], trajectory.xyz_m, rtol=0, atol=1e-6)
    rotations = Rotation.from_matrix(table[:, :, :3])
    assert _angles_deg(rotations, trajectory.rotations).max() < 1e-6
    np.testing.assert_allclose(np.loadtxt(times), trajectory.time_s, rtol=0, atol=1e-6)


def test_trajectory_formats_are_checked():
    assert trajectory_formats(None) == ()
    assert trajectory_formats("kitti") == ("kitti",)
    assert trajectory_formats(["sbet", "kitti", "sbet"]) == ("sbet", "kitti")
    with pytest.raises(ConfigError, match=r"unknown trajectory format 'las' \(--trajectory-format\): choose among"):
        trajectory_formats(["kitti", "las"])


def test_an_sbet_is_known_by_its_name_or_content_and_a_csv_named_sbet_is_text(tmp_path):
    """The corrected SBET's name (``*_sbet.out``) is found by name; an ``sbet_export.csv`` is a text export."""
    binary = write_sbet(tmp_path / "navigation.bin", trajectory_to_sbet(_drive(n=20), CRS))
    text = tmp_path / "sbet_export.csv"
    text.write_text("time,x,y,z,roll,pitch,yaw\n345600.0,385000.0,6790000.0,120.0,0,0,0\n")
    assert looks_like_sbet(tmp_path / "trajectory_corrected_sbet.out") and looks_like_sbet(binary)
    assert not looks_like_sbet(text)
    lines = tmp_path / "trajectory.dat"  # a text table of 2 x 136 bytes: the record size, but text
    lines.write_text("".join(f"{345600.0 + k:.3f},0.0,0.0,0.0,0.0,0.0,{'0' * 104}\n" for k in range(2)))
    assert lines.stat().st_size == 2 * 136 and not looks_like_sbet(lines)


# --- the heights of an SBET against the ground in the cloud ------------------------------------------------------
def _flat_ground(valid: np.ndarray | None = None) -> GroundModel:
    """A level DTM at z = 0 over 0-50 m, 1 m nodes."""
    heights = np.zeros((50, 50))
    return GroundModel(0.0, 0.0, 1.0, heights, np.ones_like(heights, bool) if valid is None else valid)


def _poses_at(z_m: float, n: int = 200) -> Trajectory:
    t = np.arange(n) * 0.1
    xyz = np.column_stack([5.0 + 0.2 * np.arange(n), np.full(n, 20.0), np.full(n, z_m)])
    return Trajectory.from_rpy(t, xyz, np.zeros((n, 3)))


def test_sbet_height_note_names_the_median_height_above_the_ground():
    ground = _flat_ground()
    assert sbet_height_note(ground, _poses_at(1.9), "a_sbet.out", "cloud.laz") is None
    assert sbet_height_note(ground, _poses_at(7.9), "a_sbet.out", "cloud.laz") is None  # 4.9 m over 3 m: not yet
    note = sbet_height_note(ground, _poses_at(19.9), "a_sbet.out", "cloud.laz")
    assert note is not None and note.startswith(
        "LAS heights look orthometric: SBET ellipsoidal heights are 19.9 m above the ground seen in the cloud"
    )
    assert "16.9 to 19.6 m" in note and "pass --geoid-offset-m" in note and "200 poses" in note
    below = sbet_height_note(ground, _poses_at(-20.0), "a_sbet.out", "cloud.laz")
    assert below is not None and "SBET heights are 20.0 m below the ground" in below


def test_sbet_height_note_counts_only_poses_over_measured_ground():
    valid = np.zeros((50, 50), bool)
    valid[:, :20] = True  # measured west of x = 20 m only; the poses run from x = 5 to 44.8 m
    trajectory = _poses_at(19.9)
    note = sbet_height_note(_flat_ground(valid), trajectory, "a_sbet.out", "cloud.laz")
    assert note is not None and "75 poses" in note
    far = Trajectory.from_rpy(trajectory.time_s, trajectory.xyz_m + [500.0, 0.0, 0.0], np.zeros((200, 3)))
    assert sbet_height_note(_flat_ground(), far, "a_sbet.out", "cloud.laz") is None  # no ground under them


# --- the simulator's pair, and `correct` through it ------------------------------------------------------------
def test_the_simulator_writes_the_sbet_pair_of_its_csv(saved_survey, tmp_path):
    """Item 4: trajectory_sbet.out + smrmsg.out beside trajectory.csv; CSV -> SBET -> CSV <= 1 mm, <= 1e-6°."""
    root = saved_survey("report", 7)
    info = read_las_info(root / "survey.laz")
    csv = read_trajectory(root / "trajectory.csv", origin_m=info.default_origin())
    sbet = read_sbet_trajectory(
        root / "trajectory_sbet.out", info.crs_wkt, smrmsg_path=root / "smrmsg.out", origin_m=info.default_origin()
    )
    np.testing.assert_allclose(sbet.time_s, csv.time_s, rtol=0, atol=1e-6)
    assert np.abs(sbet.xyz_m - csv.xyz_m).max() <= 1e-3
    assert _angles_deg(sbet.rotations, csv.rotations).max() <= 1e-6
    assert np.abs(sbet.sigma_xyz_m - csv.sigma_xyz_m).max() < 1e-4  # the 10 Hz smrmsg, interpolated
    smrmsg = read_smrmsg(root / "smrmsg.out")
    assert len(smrmsg) == pytest.approx((csv.span_s[1] - csv.span_s[0]) * 10.0, abs=2)
    # And the CSV as read, through an SBET file and back.
    write_sbet(tmp_path / "again.out", trajectory_to_sbet(csv, info.crs_wkt))
    again = read_sbet_trajectory(tmp_path / "again.out", info.crs_wkt, origin_m=csv.origin_m)
    assert np.abs(again.xyz_m - csv.xyz_m).max() <= 1e-3
    assert _angles_deg(again.rotations, csv.rotations).max() <= 1e-6


def test_the_shipped_sample_has_its_sbet_pair_at_50_hz_within_2_mb():
    """Item 5: sample_clouds/boreal_sample/ trajectory_sbet.out + smrmsg.out (scripts/sample_sbet.py) are its
    trajectory.csv, thinned to 50 Hz: every SBET pose is the CSV's at that time (<= 1 mm, <= 1e-6°)."""
    sample = Path(__file__).resolve().parents[1] / "sample_clouds" / "boreal_sample"
    sbet_path, smrmsg_path = sample / "trajectory_sbet.out", sample / "smrmsg.out"
    assert sbet_path.stat().st_size + smrmsg_path.stat().st_size <= 2_000_000
    info = read_las_info(sample / "survey.laz")
    csv = read_trajectory(sample / "trajectory.csv", origin_m=info.default_origin())
    sbet = read_sbet_trajectory(sbet_path, info.crs_wkt, smrmsg_path=smrmsg_path, origin_m=csv.origin_m)
    assert sbet.rate_hz == pytest.approx(50.0, rel=1e-3) and sbet.span_s == pytest.approx(csv.span_s, abs=1e-6)
    picked = np.searchsorted(csv.time_s, sbet.time_s)
    np.testing.assert_allclose(csv.time_s[picked], sbet.time_s, rtol=0, atol=1e-6)
    assert np.abs(sbet.xyz_m - csv.xyz_m[picked]).max() <= 1e-3
    assert _angles_deg(sbet.rotations, csv.rotations[picked]).max() <= 1e-6
    assert np.abs(sbet.sigma_xyz_m - csv.sigma_xyz_m[picked]).max() < 1e-4


@pytest.mark.slow
def test_correct_through_the_sbet_pair_matches_the_csv_run_and_writes_every_format(saved_survey, tmp_path, caplog):
    """Items 3 and 4: the simulated survey corrected through its SBET pair gives the CSV run's trajectory
    (<= 1 mm on every pose); the output folder holds the corrected SBET, KITTI and TUM, each the corrected
    trajectory again; the pair's heights fit the ground, so no geoid warning."""
    import forestslam
    from forestslam.cli import main

    root = saved_survey("report", 7)
    laz, info = root / "survey.laz", read_las_info(root / "survey.laz")
    origin = info.default_origin()
    by_csv = forestslam.correct(laz, root / "trajectory.csv", None).corrected_trajectory
    out = tmp_path / "out"
    sbet, smrmsg = root / "trajectory_sbet.out", root / "smrmsg.out"
    caplog.set_level(logging.WARNING, logger="forestslam")
    argv = ["correct", str(laz), "-t", str(sbet), "--smrmsg", str(smrmsg), "-o", str(out)]
    assert main([*argv, "--trajectory-format", "kitti"]) == 0
    assert not [r for r in caplog.records if "LAS heights" in r.getMessage()]
    added = ["trajectory_corrected_kitti.txt", "trajectory_corrected_kitti_times.txt", "trajectory_corrected_sbet.out"]
    assert sorted(p.name for p in out.iterdir()) == sorted([*OUTPUT_FILES, *added])
    assert sorted(json.loads((out / "report.json").read_text())["outputs"]) == sorted([*OUTPUT_FILES, *added])
    by_sbet = read_trajectory(out / "trajectory_corrected.csv", origin_m=origin)
    assert np.abs(by_sbet.xyz_m - by_csv.xyz_m).max() <= 1e-3  # every pose
    # The corrected SBET read again is the run's corrected trajectory; its other fields are the input's.
    back = read_sbet_trajectory(out / "trajectory_corrected_sbet.out", info.crs_wkt, origin_m=origin)
    assert np.abs(back.xyz_m - by_sbet.xyz_m).max() <= 1e-3
    assert _angles_deg(back.rotations, by_sbet.rotations).max() <= 1e-6
    written, given = read_sbet(out / "trajectory_corrected_sbet.out"), read_sbet(sbet)
    np.testing.assert_array_equal(written.time_s, given.time_s)
    for name in SBET_FIELDS[10:]:
        np.testing.assert_array_equal(getattr(written, name), getattr(given, name), err_msg=name)
    kitti = np.loadtxt(out / "trajectory_corrected_kitti.txt").reshape(-1, 3, 4)
    np.testing.assert_allclose(kitti[:, :, 3], by_sbet.xyz_m, rtol=0, atol=2e-6)  # local metres, origin_m
    assert _angles_deg(Rotation.from_matrix(kitti[:, :, :3]), by_sbet.rotations).max() <= 1e-6
    np.testing.assert_allclose(np.loadtxt(out / "trajectory_corrected_kitti_times.txt"), by_sbet.time_s, atol=1e-6)
    tum = read_trajectory(out / "trajectory_corrected.tum", origin_m=origin)
    assert np.abs(tum.xyz_m - by_sbet.xyz_m).max() <= 2e-6
    assert _angles_deg(tum.rotations, by_sbet.rotations).max() <= 1e-6


@pytest.mark.slow
def test_an_sbet_18_m_too_high_warns_once_with_the_height_it_found(saved_survey, tmp_path, caplog):
    """Ellipsoidal SBET heights over an orthometric cloud (N = 18 m) and no --geoid-offset-m: one warning
    with the sensor's height above the DTM (1.9 m mount + 18 m); --geoid-offset-m 18 silences it."""
    import forestslam

    root = saved_survey("report", 7)
    given = read_sbet(root / "trajectory_sbet.out")
    higher = {name: getattr(given, name) for name in SBET_FIELDS}
    higher["height_m"] = given.height_m + 18.0
    shifted = write_sbet(tmp_path / "high_sbet.out", SbetRecords(**higher))
    laz, smrmsg = root / "survey.laz", root / "smrmsg.out"
    caplog.set_level(logging.WARNING, logger="forestslam")
    result = forestslam.correct(laz, shifted, None, smrmsg_path=smrmsg)
    warnings = [r.getMessage() for r in caplog.records if "LAS heights look orthometric" in r.getMessage()]
    assert len(warnings) == 1, warnings
    height = float(warnings[0].split("SBET ellipsoidal heights are ")[1].split(" m above")[0])
    assert 18.0 + 1.5 < height < 18.0 + 2.3, warnings[0]  # the 1.9 m mount, over a DTM good to centimetres
    assert "high_sbet.out against survey.laz" in warnings[0] and "pass --geoid-offset-m" in warnings[0]
    assert warnings[0] in result.input_checks["notes"]
    caplog.clear()
    forestslam.correct(laz, shifted, None, smrmsg_path=smrmsg, geoid_offset_m=18.0)
    assert not [r for r in caplog.records if "LAS heights" in r.getMessage()]
