"""reproject_cloud: every point moved by p' = T'(t)·T(t)⁻¹·p, everything else byte for byte, whatever the chunks."""

from __future__ import annotations

import numpy as np
import pytest

from forestslam.errors import OutputError
from forestslam.geometry.pose import Trajectory, reproject_points
from forestslam.io.las_header import read_las_info
from forestslam.io.las_read import read_points
from forestslam.io.las_write import write_points
from forestslam.reproject import reproject_cloud

ORIGIN_M = np.array([385_000.0, 6_790_000.0, 0.0])
N_POINTS = 5_000


@pytest.fixture
def survey(tmp_path):
    """A LAZ of points scanned over 10 s, some before and after the trajectory, and two trajectories."""
    rng = np.random.default_rng(21)
    t = np.arange(100.0, 110.0, 0.005)
    xyz = np.column_stack([1.2 * (t - 100.0), 0.5 * np.sin(t), np.full_like(t, 1.8)])
    rpy = np.column_stack([np.sin(t), np.cos(t), 30.0 + 5 * t])
    source = Trajectory.from_rpy(t, xyz, rpy, origin_m=ORIGIN_M)
    target = Trajectory.from_rpy(
        t, xyz + [0.2, -0.1, 0.03] + 0.05 * np.sin(t / 2)[:, None], rpy + [0.05, -0.02, 0.3], origin_m=ORIGIN_M
    )
    times = np.sort(rng.uniform(99.0, 111.0, N_POINTS))  # about 1/6 outside 100…110 s
    local = rng.uniform([0, -20, 0], [20, 20, 15], (N_POINTS, 3))
    path = tmp_path / "survey.laz"
    write_points(
        path,
        local + ORIGIN_M + 50.0,
        gps_time_s=times,
        offsets=ORIGIN_M,
        fields={"intensity": rng.integers(0, 65535, N_POINTS)},
    )
    return path, source, target


def test_points_move_by_the_correction_and_nothing_else_changes(survey, tmp_path):
    path, source, target = survey
    counts = reproject_cloud(path, tmp_path / "out.laz", source, target, chunk_points=777)
    before = read_points(path, origin_m=ORIGIN_M, fields=("intensity",))
    after = read_points(tmp_path / "out.laz", origin_m=ORIGIN_M, fields=("intensity",))
    inside = (before.gps_time_s >= 100.0) & (before.gps_time_s <= source.time_s[-1])
    assert counts == {"points": N_POINTS, "points_outside_trajectory": int(np.count_nonzero(~inside))}
    expected = reproject_points(before.xyz_m[inside], before.gps_time_s[inside], source, target)
    np.testing.assert_allclose(after.xyz_m[inside], expected, atol=0.0005 + 1e-9)  # half the 1 mm scale
    np.testing.assert_array_equal(after.xyz_m[~inside], before.xyz_m[~inside])
    np.testing.assert_array_equal(after.gps_time_s, before.gps_time_s)
    np.testing.assert_array_equal(after.fields["intensity"], before.fields["intensity"])
    a, b = read_las_info(path), read_las_info(tmp_path / "out.laz")
    np.testing.assert_allclose(b.mins, after.xyz_m.min(axis=0) + ORIGIN_M, atol=1e-9)
    assert (a.point_count, a.scales.tolist(), a.offsets.tolist()) == (
        b.point_count,
        b.scales.tolist(),
        b.offsets.tolist(),
    )


def test_chunk_size_does_not_change_a_byte(survey, tmp_path):
    path, source, target = survey
    reproject_cloud(path, tmp_path / "one.laz", source, target, chunk_points=N_POINTS)
    reproject_cloud(path, tmp_path / "many.laz", source, target, chunk_points=333)
    assert (tmp_path / "one.laz").read_bytes() == (tmp_path / "many.laz").read_bytes()


def test_correction_beyond_the_int32_range_leaves_no_file(survey, tmp_path):
    path, source, target = survey
    far = target.with_poses(target.xyz_m + [0.0, 3_000_000.0, 0.0], target.quat_xyzw)
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(OutputError, match=r"points have new y outside"):
        reproject_cloud(path, out / "corrected.laz", source, far)
    assert list(out.iterdir()) == []
