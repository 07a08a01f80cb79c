"""Properties that hold for any input: trajectory text parsing and pose interpolation.

* Any valid trajectory written as text, in any column order, separator, number of decimals, with
  comments, blank lines and extra columns, reads back equal to what was written, to its precision.
* Any garbage line in a valid file either is harmless (a comment, a blank, a valid row) or gives an
  :class:`InputFormatError` naming that line; never another exception.
* :meth:`Trajectory.interpolate` returns the samples at sample times, stays on the segment and on the
  slerp between them, does not care about the order of the times asked, and refuses times outside.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from forestslam.errors import InputFormatError
from forestslam.geometry.pose import Trajectory
from forestslam.io.trajectory import REQUIRED_COLUMNS, read_trajectory

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
ORIGIN_M = np.array([385_000.0, 6_790_000.0, 100.0])
ANGLE_LIMITS_DEG = {"roll": 180.0, "pitch": 90.0, "yaw": 360.0}


# --- strategies -----------------------------------------------------------------------------------------
@st.composite
def trajectory_tables(draw):
    """(values by column name, decimals by column name) of a valid CSV trajectory, already rounded."""
    n = draw(st.integers(2, 30))
    decimals = {"time": draw(st.integers(0, 6)), "xyz": draw(st.integers(0, 6)), "angle": draw(st.integers(0, 8))}
    step = 10.0 ** -decimals["time"]
    # Whole steps of the written precision, so rounding can never make two times equal.
    steps = np.array(draw(st.lists(st.integers(1, 10_000), min_size=n - 1, max_size=n - 1)), dtype=np.float64)
    t0 = draw(st.integers(0, 10**9)) * step
    values = {"time": np.round(t0 + np.concatenate([[0.0], np.cumsum(steps)]) * step, decimals["time"])}
    for axis, centre in zip("xyz", ORIGIN_M):
        v = draw(st.lists(st.floats(-5_000, 5_000), min_size=n, max_size=n))
        values[axis] = np.round(centre + np.array(v), decimals["xyz"])
    for name, limit in ANGLE_LIMITS_DEG.items():
        v = draw(st.lists(st.floats(-limit, limit), min_size=n, max_size=n))
        values[name] = np.round(np.array(v), decimals["angle"])
    return values, decimals


def _format(values: dict, decimals: dict, order: list[str], sep: str, extra: bool, comments: bool) -> tuple[str, int]:
    """The CSV text, and the number of decimals each column was written with."""
    n = len(values["time"])
    digits = {
        "time": decimals["time"],
        **{a: decimals["xyz"] for a in "xyz"},
        **{a: decimals["angle"] for a in ANGLE_LIMITS_DEG},
    }
    header = order + (["quality"] if extra else [])
    lines = ([("# exported by a test\n")] if comments else []) + [sep.join(header) + "\n"]
    for i in range(n):
        fields = [f"{values[c][i]:.{digits[c]}f}" for c in order] + (["fix"] if extra else [])
        if comments and i % 5 == 2:
            lines.append("\n# a comment between rows\n")
        lines.append(sep.join(fields) + "\n")
    return "".join(lines), digits


garbage_lines = st.text(
    alphabet=st.characters(blacklist_categories=("Cc", "Cs", "Zl", "Zp"), blacklist_characters="\ufeff"),
    min_size=0,
    max_size=40,
)


# --- parsing ---------------------------------------------------------------------------------------------
@SETTINGS
@given(
    trajectory_tables(),
    st.permutations(REQUIRED_COLUMNS),
    st.sampled_from([",", " ", "\t", ", "]),
    st.booleans(),
    st.booleans(),
    st.booleans(),
)
def test_any_valid_trajectory_text_reads_back_as_written(tmp_path, table, order, sep, extra, comments, crlf):
    values, decimals = table
    text, digits = _format(values, decimals, list(order), sep, extra, comments)
    path = tmp_path / "t.csv"
    path.write_bytes(text.replace("\n", "\r\n").encode() if crlf else text.encode())
    traj = read_trajectory(path, origin_m=ORIGIN_M)
    half_ulp = lambda c: 0.5 * 10.0 ** -digits[c] + 1e-9  # noqa: E731 - the precision a column was written with
    np.testing.assert_allclose(traj.time_s, values["time"], rtol=0, atol=half_ulp("time"))
    world = traj.xyz_m + traj.origin_m
    for i, axis in enumerate("xyz"):
        np.testing.assert_allclose(world[:, i], values[axis], rtol=0, atol=half_ulp(axis) + 1e-6)
    expected = Rotation.from_euler(
        "ZYX", np.column_stack([values["yaw"], values["pitch"], values["roll"]]), degrees=True
    )
    assert np.rad2deg(np.max((traj.rotations.inv() * expected).magnitude())) < 1e-6


@SETTINGS
@given(trajectory_tables(), garbage_lines, st.data())
def test_a_garbage_line_is_harmless_or_named(tmp_path, table, garbage, data):
    values, decimals = table
    text, _ = _format(values, decimals, list(REQUIRED_COLUMNS), ",", extra=False, comments=False)
    lines = text.splitlines()
    k = data.draw(st.integers(2, len(lines) + 1), label="file line of the garbage")  # after the header
    lines.insert(k - 1, garbage)
    path = tmp_path / "t.csv"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    try:
        traj = read_trajectory(path, origin_m=ORIGIN_M)
    except InputFormatError as exc:
        message = str(exc)
        assert str(path) in message and "\n" not in message
        assert re.search(rf"\bline {k}\b", message), (garbage, k, message)
    else:  # the garbage was a blank, a comment or itself a valid row
        content = garbage.split("#", 1)[0].strip()
        assert len(traj) == len(values["time"]) + (1 if content else 0), (garbage, k)


@SETTINGS
@given(st.binary(min_size=1, max_size=200), st.sampled_from(["t.csv", "t.tum", "t.txt"]))
def test_any_bytes_load_or_raise_input_format_error(tmp_path, raw, name):
    path = tmp_path / name
    path.write_bytes(raw)
    try:
        read_trajectory(path)
    except InputFormatError as exc:
        assert str(path) in str(exc)


# --- interpolation ---------------------------------------------------------------------------------------
@st.composite
def trajectories(draw):
    n = draw(st.integers(2, 12))
    steps = draw(st.lists(st.floats(1e-3, 10.0), min_size=n - 1, max_size=n - 1))
    t = draw(st.floats(0.0, 5e8)) + np.concatenate([[0.0], np.cumsum(steps)])
    assume(np.all(np.diff(t) > 0))
    xyz = np.array(draw(st.lists(st.tuples(*[st.floats(-1000, 1000)] * 3), min_size=n, max_size=n)))
    quat = np.array(draw(st.lists(st.tuples(*[st.floats(-1, 1)] * 4), min_size=n, max_size=n)))
    assume(np.all(np.linalg.norm(quat, axis=1) > 0.1))
    return Trajectory(t, xyz, quat)


@SETTINGS
@given(trajectories())
def test_interpolation_at_sample_times_returns_the_samples(traj):
    xyz, rot = traj.interpolate(traj.time_s)
    np.testing.assert_allclose(xyz, traj.xyz_m, rtol=0, atol=1e-9)
    assert np.max((rot.inv() * traj.rotations).magnitude()) < 1e-6


@SETTINGS
@given(trajectories(), st.lists(st.floats(0.0, 1.0), min_size=1, max_size=20), st.data())
def test_interpolation_between_samples_stays_on_the_segment_and_the_slerp(traj, fractions, data):
    i = data.draw(st.integers(0, len(traj) - 2), label="segment")
    ta, tb = traj.time_s[i], traj.time_s[i + 1]
    t = np.clip(ta + np.array(fractions) * (tb - ta), ta, tb)
    w = (t - ta) / (tb - ta)
    xyz, rot = traj.interpolate(t)
    a, b = traj.xyz_m[i], traj.xyz_m[i + 1]
    np.testing.assert_allclose(xyz, a + w[:, None] * (b - a), rtol=0, atol=1e-6)
    lo, hi = np.minimum(a, b) - 1e-6, np.maximum(a, b) + 1e-6  # between the two samples, axis by axis
    assert np.all((xyz >= lo) & (xyz <= hi))
    ra, rb = traj.rotations[i], traj.rotations[i + 1]
    total = (ra.inv() * rb).magnitude()
    from_a = (ra.inv() * rot).magnitude()
    to_b = (rot.inv() * rb).magnitude()
    # On the shorter great-circle arc: the two parts add up to the whole, in the proportion w.
    np.testing.assert_allclose(from_a + to_b, total, rtol=0, atol=1e-6)
    np.testing.assert_allclose(from_a, w * total, rtol=0, atol=1e-6)


@SETTINGS
@given(trajectories(), st.lists(st.floats(0.0, 1.0), min_size=2, max_size=30), st.randoms())
def test_interpolation_does_not_depend_on_the_order_of_the_times(traj, fractions, rng):
    t0, t1 = traj.span_s
    t = np.clip(t0 + np.array(fractions) * (t1 - t0), t0, t1)
    order = list(range(len(t)))
    rng.shuffle(order)
    xyz, rot = traj.interpolate(t)
    xyz_s, rot_s = traj.interpolate(t[order])
    np.testing.assert_array_equal(xyz_s, xyz[order])  # each time is interpolated on its own
    np.testing.assert_array_equal(rot_s.as_quat(), rot[order].as_quat())
    # Along one segment, a later time never lies farther back: progress along it is monotone.
    a, b = traj.xyz_m[0], traj.xyz_m[1]
    d = b - a
    ta, tb = traj.time_s[0], traj.time_s[1]
    ts = np.sort(np.clip(ta + np.array(fractions) * (tb - ta), ta, tb))
    progress = (traj.interpolate(ts)[0] - a) @ d
    assert np.all(np.diff(progress) >= -1e-6 * (1 + d @ d))


@SETTINGS
@given(
    trajectories(),
    st.one_of(st.floats(allow_nan=False, allow_infinity=False, min_value=1e-6, max_value=1e6), st.just(float("nan"))),
    st.booleans(),
)
def test_interpolation_outside_the_span_is_refused(traj, beyond_s, before):
    t0, t1 = traj.span_s
    t = t0 - beyond_s if before else t1 + beyond_s
    assume(np.isnan(t) or not t0 <= t <= t1)
    with pytest.raises(InputFormatError, match="outside the trajectory span"):
        traj.interpolate(np.array([t0, t]))
