"""Trajectory files: round trips in every format, every malformed input with its own message."""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from forestslam.errors import InputFormatError, OutputError
from forestslam.geometry.pose import Trajectory
from forestslam.io.trajectory import read_trajectory, trajectory_summary, write_trajectory

WORLD_ORIGIN_M = np.array([385_000.0, 6_790_000.0, 100.0])


def _survey(n=400, rate_hz=200.0, seed=0, sigmas=True, t0_s=462_000_000.0):
    """A wiggly drive near (385000, 6790000, 120) in adjusted standard GPS time."""
    rng = np.random.default_rng(seed)
    t = t0_s + np.arange(n) / rate_hz
    s = np.arange(n) / rate_hz
    xyz = np.column_stack([37.123456 + 1.2 * s, 51.5 + 3 * np.sin(s), 20.0 + 0.1 * np.cos(3 * s)])
    rpy = np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-4, 4, n), rng.uniform(-180, 180, n)])
    kw = {}
    if sigmas:
        kw = dict(sigma_xyz_m=rng.uniform(0.01, 0.3, (n, 3)), sigma_rpy_deg=rng.uniform(0.001, 0.05, (n, 3)))
    return Trajectory.from_rpy(t, xyz, rpy, origin_m=WORLD_ORIGIN_M, **kw)


def _assert_same(a: Trajectory, b: Trajectory, *, sigmas=True):
    np.testing.assert_allclose(a.time_s, b.time_s, rtol=0, atol=1e-6)
    np.testing.assert_allclose(a.xyz_m + a.origin_m, b.xyz_m + b.origin_m, rtol=0, atol=1e-6)
    assert np.rad2deg(np.max((a.rotations.inv() * b.rotations).magnitude())) < 1e-7
    if sigmas:
        for name in ("sigma_xyz_m", "sigma_rpy_deg"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-6)


def _write_text(path, text):
    path.write_text(text, encoding="utf-8")
    return path


# --- round trips ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("include_sigmas", [True, False])
@pytest.mark.parametrize("separator", [",", " ", "\t"])
def test_csv_round_trip(tmp_path, include_sigmas, separator):
    traj = _survey()
    path = write_trajectory(tmp_path / "traj.csv", traj, include_sigmas=include_sigmas)
    if separator != ",":
        path.write_text(path.read_text().replace(",", separator))
    back = read_trajectory(path)
    _assert_same(traj, back, sigmas=include_sigmas)
    assert (back.sigma_xyz_m is None) == (not include_sigmas)
    np.testing.assert_array_equal(back.origin_m, WORLD_ORIGIN_M)


def test_csv_header_lists_sigma_columns_only_when_asked(tmp_path):
    def first(p):
        return p.read_text().split("\n", 1)[0]

    assert (
        first(write_trajectory(tmp_path / "a.csv", _survey())) == "time,x,y,z,roll,pitch,yaw,sx,sy,sz,sroll,spitch,syaw"
    )
    assert first(write_trajectory(tmp_path / "b.csv", _survey(), include_sigmas=False)) == "time,x,y,z,roll,pitch,yaw"
    assert first(write_trajectory(tmp_path / "c.csv", _survey(sigmas=False))) == "time,x,y,z,roll,pitch,yaw"


@pytest.mark.parametrize("name", ["traj.tum", "traj.txt"])
def test_tum_round_trip_detected_by_suffix_and_by_content(tmp_path, name):
    traj = _survey(sigmas=False)
    path = write_trajectory(tmp_path / name, traj, fmt="tum")
    assert path.read_text().startswith("# timestamp tx ty tz qx qy qz qw\n")
    _assert_same(traj, read_trajectory(path), sigmas=False)


def test_world_coordinates_survive_to_a_micrometre(tmp_path):
    traj = _survey()
    back = read_trajectory(write_trajectory(tmp_path / "t.csv", traj))
    world = back.xyz_m + back.origin_m
    assert np.all(np.abs(world[:, 0] - 385_000) < 100) and np.all(np.abs(world[:, 1] - 6_790_000) < 100)
    np.testing.assert_allclose(world, traj.xyz_m + traj.origin_m, rtol=0, atol=1e-6)


def test_default_origin_floors_the_first_pose_to_100_m(tmp_path):
    path = _write_text(
        tmp_path / "t.csv",
        "time,x,y,z,roll,pitch,yaw\n1.0,385123.25,6790456.5,121.75,0,0,0\n2.0,385124.25,6790457.5,122.75,0,0,0\n",
    )
    traj = read_trajectory(path)
    np.testing.assert_array_equal(traj.origin_m, [385100.0, 6790400.0, 100.0])
    np.testing.assert_allclose(traj.xyz_m[0], [23.25, 56.5, 21.75], atol=1e-9)


def test_explicit_origin_and_time_offset(tmp_path):
    traj = _survey(n=10, sigmas=False)
    path = write_trajectory(tmp_path / "t.csv", traj)
    back = read_trajectory(path, origin_m=[385_010.0, 6_790_020.0, 0.0], time_offset_s=-461_801_600.0)
    np.testing.assert_array_equal(back.origin_m, [385_010.0, 6_790_020.0, 0.0])
    np.testing.assert_allclose(back.xyz_m + back.origin_m, traj.xyz_m + traj.origin_m, atol=1e-6)
    np.testing.assert_allclose(back.time_s, traj.time_s - 461_801_600.0, atol=1e-6)


def test_header_any_case_any_order_extra_columns_ignored(tmp_path):
    path = _write_text(
        tmp_path / "t.csv",
        "Yaw, Status ,X,y,Z,TIME,roll,Pitch,quality\n"
        "90,FIX,385000.5,6790000.5,120,10.0,1,2,0.9\n"
        "91,FLOAT,385001.5,6790001.5,121,10.005,1,2,0.8\n",
    )
    traj = read_trajectory(path)
    np.testing.assert_allclose(traj.time_s, [10.0, 10.005])
    np.testing.assert_allclose(traj.xyz_m + traj.origin_m, [[385000.5, 6790000.5, 120], [385001.5, 6790001.5, 121]])
    np.testing.assert_allclose(traj.rpy_deg, [[1, 2, 90], [1, 2, 91]], atol=1e-9)


def test_comments_blank_lines_crlf_and_bom_are_accepted(tmp_path):
    text = (
        "\ufeff# exported by SBET tool\r\n\r\ntime,x,y,z,roll,pitch,yaw\r\n# after the header\r\n"
        "1.0,0,0,0,0,0,0\r\n\r\n2.0,1,0,0,0,0,0  # trailing note\r\n3.0,2,0,0,0,0,0\r\n"
    )
    traj = read_trajectory(_write_text(tmp_path / "t.csv", text))
    np.testing.assert_allclose(traj.time_s, [1.0, 2.0, 3.0])


def test_sigma_columns_are_read_as_given(tmp_path):
    path = _write_text(
        tmp_path / "t.csv",
        "time x y z roll pitch yaw sx sy sz sroll spitch syaw\n"
        "1 0 0 0 0 0 0 0.01 0.02 0.03 0.1 0.2 0.3\n2 1 0 0 0 0 0 0.04 0.05 0.06 0.4 0.5 0.6\n",
    )
    traj = read_trajectory(path)
    np.testing.assert_allclose(traj.sigma_xyz_m, [[0.01, 0.02, 0.03], [0.04, 0.05, 0.06]])
    np.testing.assert_allclose(traj.sigma_rpy_deg, [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])


def test_fast_and_slow_parsers_agree(tmp_path):
    traj = _survey(n=5000)
    text = write_trajectory(tmp_path / "fast.csv", traj).read_text()
    lines = text.split("\n")
    header, rows = lines[0], lines[1:-1]
    slow = header + ",status\n" + "".join(f"{r},FIX\n" for r in rows)  # a text column forces the slow path
    a = read_trajectory(tmp_path / "fast.csv")
    b = read_trajectory(_write_text(tmp_path / "slow.csv", slow))
    for name in ("time_s", "xyz_m", "quat_xyzw", "sigma_xyz_m", "sigma_rpy_deg"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_gimbal_lock_rotations_round_trip(tmp_path):
    traj = Trajectory.from_rpy([0.0, 1.0, 2.0], np.zeros((3, 3)), [[30.0, 90.0, 10.0], [0, -90.0, 45.0], [1, 2, 3]])
    _assert_same(traj, read_trajectory(write_trajectory(tmp_path / "t.csv", traj)), sigmas=False)


def test_write_refuses_to_replace_its_input_and_unknown_formats(tmp_path):
    traj = _survey(n=5)
    path = write_trajectory(tmp_path / "t.csv", traj)
    before = path.read_text()
    with pytest.raises(OutputError, match="input file"):
        write_trajectory(path, traj, protect=(path,))
    with pytest.raises(OutputError, match="csv, tum"):
        write_trajectory(tmp_path / "t.kml", traj, fmt="kml")
    with pytest.raises(OutputError, match="does not exist"):
        write_trajectory(tmp_path / "missing" / "t.csv", traj)
    assert path.read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.csv"]  # no partial files left behind


# --- malformed inputs ----------------------------------------------------------------------------------
HEADER = "time,x,y,z,roll,pitch,yaw\n"
ROW1 = "1.0,385000,6790000,120,0,0,0\n"
ROW2 = "2.0,385001,6790000,120,0,0,0\n"

ERROR_CASES = [
    # (id, file name, content, words every message must contain)
    ("empty", "t.csv", "", ["empty"]),
    ("only comments", "t.csv", "# nothing\n\n# here\n", ["empty"]),
    ("header only", "t.csv", HEADER, ["at least 2", "found 0"]),
    ("one row", "t.csv", HEADER + ROW1, ["at least 2", "found 1"]),
    ("missing columns", "t.csv", "time,x,y,z,yaw\n1,2,3,4,5\n", ["roll, pitch", "header found", "'time,x,y,z,yaw'"]),
    (
        "partial sigma group",
        "t.csv",
        HEADER.strip() + ",sx,sy\n" + "1,0,0,0,0,0,0,1,1\n2,1,0,0,0,0,0,1,1\n",
        ["lacks sz", "sx,sy,sz"],
    ),
    (
        "partial angle sigma group",
        "t.csv",
        HEADER.strip() + ",syaw\n1,0,0,0,0,0,0,1\n2,1,0,0,0,0,0,1\n",
        ["lacks sroll, spitch"],
    ),
    ("duplicate header column", "t.csv", "time,x,x,y,z,roll,pitch,yaw\n", ["'x' appears twice"]),
    ("non-numeric", "t.csv", HEADER + ROW1 + "2.0,385001,abc,120,0,0,0\n", ["line 3", "column 'y'", "'abc'"]),
    ("empty field", "t.csv", HEADER + ROW1 + "2.0,385001,,120,0,0,0\n", ["line 3", "column 'y'", "empty"]),
    ("NaN", "t.csv", HEADER + ROW1 + "2.0,385001,6790000,nan,0,0,0\n", ["line 3", "column 'z'", "not a finite"]),
    ("inf", "t.csv", HEADER + ROW1 + "2.0,385001,6790000,120,inf,0,0\n", ["line 3", "column 'roll'", "finite"]),
    (
        "NaN after comments",
        "t.csv",
        "# c\n" + HEADER + "# c\n" + ROW1 + "\n" + "2.0,nan,6790000,120,0,0,0\n",
        ["line 6", "column 'x'"],
    ),
    (
        "duplicate time",
        "t.csv",
        HEADER + ROW1 + ROW1.replace("385000", "385002"),
        ["line 3", "repeats line 2", "1.000000 s", "increase strictly"],
    ),
    (
        "shuffled times",
        "t.csv",
        HEADER + ROW1 + ROW2 + "1.5,385001,6790000,120,0,0,0\n",
        ["line 4", "(1.500000 s) goes back from line 3 (2.000000 s)"],
    ),
    (
        "roll out of range",
        "t.csv",
        HEADER + ROW1 + "2.0,385001,6790000,120,181,0,0\n",
        ["line 3", "column 'roll'", "181", "[-180, 180]"],
    ),
    (
        "pitch out of range",
        "t.csv",
        HEADER + ROW1 + "2.0,385001,6790000,120,0,-90.5,0\n",
        ["line 3", "column 'pitch'", "[-90, 90]"],
    ),
    (
        "yaw out of range",
        "t.csv",
        HEADER + "1.0,385000,6790000,120,0,0,400\n" + ROW2,
        ["line 2", "column 'yaw'", "400", "[-360, 360]"],
    ),
    (
        "negative sigma",
        "t.csv",
        "time,x,y,z,roll,pitch,yaw,sx,sy,sz\n1,0,0,0,0,0,0,1,1,1\n2,1,0,0,0,0,0,1,-1,1\n",
        ["line 3", "column 'sy'"],
    ),
    ("too few values", "t.csv", HEADER + ROW1 + "2.0,385001,6790000,120,0,0\n", ["line 3", "6 values", "7 columns"]),
    ("too many values", "t.csv", HEADER + ROW1 + "2.0,385001,6790000,120,0,0,0,9\n", ["line 3", "8 values"]),
    ("numbers but no header", "t.csv", ROW1 + ROW2, ["line 1", "no header", "time,x,y,z,roll,pitch,yaw"]),
    (
        "TUM zero quaternion",
        "t.tum",
        "# tum\n1 0 0 0 0 0 0 1\n2 1 0 0 0 0 0 0\n",
        ["line 3", "qx,qy,qz,qw", "zero norm"],
    ),
    ("TUM short row", "t.tum", "1 0 0 0 0 0 0 1\n2 1 0 0 0 0 1\n", ["line 2", "7 values", "TUM format has 8"]),
    ("TUM text", "t.tum", "1 0 0 0 0 0 0 1\n2 1 0 0 0 0 x 1\n", ["line 2", "column 'qz'"]),
    ("TUM times back", "t.txt", "2 0 0 0 0 0 0 1\n1 1 0 0 0 0 0 1\n", ["line 2", "column 'timestamp'"]),
]


@pytest.mark.parametrize("name, content, words", [c[1:] for c in ERROR_CASES], ids=[c[0] for c in ERROR_CASES])
def test_malformed_trajectories_raise_named_errors(tmp_path, name, content, words):
    path = _write_text(tmp_path / name, content)
    with pytest.raises(InputFormatError) as info:
        read_trajectory(path)
    message = str(info.value)
    assert str(path) in message
    for word in words:
        assert word in message, f"{word!r} not in {message!r}"
    assert "\n" not in message and "Traceback" not in message


def test_missing_unreadable_and_binary_files(tmp_path):
    with pytest.raises(InputFormatError, match="does not exist"):
        read_trajectory(tmp_path / "nope.csv")
    with pytest.raises(InputFormatError, match="is a folder"):
        read_trajectory(tmp_path)
    (tmp_path / "bin.csv").write_bytes(b"time,x\n\xff\xfe\x00\x01")
    with pytest.raises(InputFormatError, match="not a UTF-8 text file .*line 2"):
        read_trajectory(tmp_path / "bin.csv")


def test_non_finite_time_offset_is_refused(tmp_path):
    path = _write_text(tmp_path / "t.csv", HEADER + ROW1 + ROW2)
    with pytest.raises(InputFormatError, match="time offset"):
        read_trajectory(path, time_offset_s=float("nan"))


# --- summary -------------------------------------------------------------------------------------------
def test_summary_reports_rate_gaps_and_path_length():
    t = np.concatenate([np.arange(0.0, 10.0, 0.005), np.arange(12.0, 20.0, 0.005)])
    xyz = np.column_stack([t * 2.0, np.zeros_like(t), np.zeros_like(t)])  # 2 m/s along x
    summary = trajectory_summary(Trajectory.from_rpy(t, xyz, np.zeros((t.size, 3))))
    assert summary["n_samples"] == t.size
    assert summary["span_s"] == [0.0, pytest.approx(19.995)]
    assert summary["duration_s"] == pytest.approx(19.995)
    assert summary["rate_hz"] == pytest.approx(200.0)
    assert len(summary["gaps"]) == 1
    assert summary["gaps"][0]["start_s"] == pytest.approx(9.995)
    assert summary["gaps"][0]["length_s"] == pytest.approx(2.005)
    assert summary["path_length_m"] == pytest.approx(2.0 * 19.995)


# --- properties ----------------------------------------------------------------------------------------
@st.composite
def world_trajectories(draw):
    n = draw(st.integers(2, 20))
    steps = draw(st.lists(st.floats(1e-3, 100.0), min_size=n - 1, max_size=n - 1))
    t = draw(st.floats(0.0, 1e9)) + np.concatenate([[0.0], np.cumsum(steps)])
    local = np.array(draw(st.lists(st.tuples(*[st.floats(-2000, 2000)] * 3), min_size=n, max_size=n)))
    rpy = np.array(
        draw(
            st.lists(st.tuples(st.floats(-180, 180), st.floats(-90, 90), st.floats(-360, 360)), min_size=n, max_size=n)
        )
    )
    kw = {}
    if draw(st.booleans()):
        kw["sigma_xyz_m"] = np.array(draw(st.lists(st.tuples(*[st.floats(0, 10)] * 3), min_size=n, max_size=n)))
    if draw(st.booleans()):
        kw["sigma_rpy_deg"] = np.array(draw(st.lists(st.tuples(*[st.floats(0, 5)] * 3), min_size=n, max_size=n)))
    return Trajectory.from_rpy(t, local, rpy, origin_m=[385_000.0, 6_790_000.0, 120.0], **kw)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(world_trajectories(), st.sampled_from(["csv", "tum"]))
def test_any_valid_trajectory_round_trips(tmp_path, traj, fmt):
    path = write_trajectory(tmp_path / f"t.{fmt}", traj, fmt=fmt)
    back = read_trajectory(path, origin_m=traj.origin_m)
    np.testing.assert_allclose(back.time_s, traj.time_s, rtol=0, atol=1e-6)
    np.testing.assert_allclose(back.xyz_m, traj.xyz_m, rtol=0, atol=1e-6)
    assert np.rad2deg(np.max((back.rotations.inv() * traj.rotations).magnitude())) < 1e-7
    for name in ("sigma_xyz_m", "sigma_rpy_deg"):
        expected = getattr(traj, name) if fmt == "csv" else None
        if expected is None:
            assert getattr(back, name) is None
        else:
            np.testing.assert_allclose(getattr(back, name), expected, rtol=0, atol=1e-6)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=14, max_size=14),
    st.sampled_from([",", " "]),
)
def test_any_numbers_either_load_or_raise_input_format_error(tmp_path, values, sep):
    header = sep.join(["time", "x", "y", "z", "roll", "pitch", "yaw"])
    rows = [sep.join(repr(v) for v in values[:7]), sep.join(repr(v) for v in values[7:])]
    path = _write_text(tmp_path / "t.csv", header + "\n" + "\n".join(rows) + "\n")
    try:
        traj = read_trajectory(path)
    except InputFormatError as exc:
        assert re.search(r"line [23]|at least|zero norm", str(exc)), str(exc)
    else:
        assert len(traj) == 2
