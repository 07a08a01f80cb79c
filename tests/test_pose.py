"""Rotation conventions, interpolation and reprojection of forestslam.geometry.pose against known answers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp

from forestslam.errors import InputFormatError
from forestslam.geometry.pose import (
    Trajectory,
    reproject_points,
    rotation_from_rpy_deg,
    rpy_deg_from_rotation,
    slerp_quats,
    transform_points,
)

BODY_X, BODY_Y, BODY_Z = np.eye(3)


# --- rotation conventions ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "rpy_deg, body, world",
    [
        ((0, 0, 90), BODY_X, (0, 1, 0)),  # yaw 90°: forward points north
        ((0, 0, 90), BODY_Y, (-1, 0, 0)),  # ... and left points west
        ((0, 90, 0), BODY_X, (0, 0, -1)),  # pitch 90° (Ry): nose down
        ((0, 90, 0), BODY_Z, (1, 0, 0)),
        ((90, 0, 0), BODY_Y, (0, 0, 1)),  # roll 90°: left points up
        ((90, 0, 0), BODY_Z, (0, -1, 0)),
        ((0, 0, 0), BODY_X, (1, 0, 0)),
    ],
)
def test_single_axis_rotations_map_body_axes_as_drawn(rpy_deg, body, world):
    np.testing.assert_allclose(rotation_from_rpy_deg(np.array(rpy_deg, float)).apply(body), world, atol=1e-15)


def _rz_ry_rx(roll, pitch, yaw):
    """R = Rz(yaw) · Ry(pitch) · Rx(roll), written out by hand (radians)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


@pytest.mark.parametrize("rpy_deg", [(10.0, 20.0, 30.0), (-35.0, 12.5, 170.0), (179.0, -80.0, -135.0), (3, 4, 355)])
def test_combined_rotation_is_rz_ry_rx(rpy_deg):
    expected = _rz_ry_rx(*np.deg2rad(rpy_deg))
    np.testing.assert_allclose(rotation_from_rpy_deg(np.array(rpy_deg)).as_matrix(), expected, atol=1e-14)


def test_closed_form_quaternion_matches_scipy_intrinsic_zyx():
    rng = np.random.default_rng(1)
    rpy = np.column_stack([rng.uniform(-180, 180, 500), rng.uniform(-90, 90, 500), rng.uniform(-360, 360, 500)])
    ours = rotation_from_rpy_deg(rpy)
    scipy_zyx = Rotation.from_euler("ZYX", rpy[:, ::-1], degrees=True)
    assert np.max((ours.inv() * scipy_zyx).magnitude()) < 1e-12


def test_rpy_quat_rpy_round_trip_away_from_gimbal_lock():
    rng = np.random.default_rng(2)
    rpy = np.column_stack([rng.uniform(-179, 179, 1000), rng.uniform(-85, 85, 1000), rng.uniform(-179, 179, 1000)])
    back = rpy_deg_from_rotation(Rotation.from_quat(rotation_from_rpy_deg(rpy).as_quat()))
    np.testing.assert_allclose(back, rpy, atol=1e-9)


def test_yaw_comes_back_within_plus_minus_180():
    rpy = rpy_deg_from_rotation(rotation_from_rpy_deg(np.array([[0.0, 0.0, 350.0], [0.0, 0.0, -200.0]])))
    np.testing.assert_allclose(rpy[:, 2], [-10.0, 160.0], atol=1e-9)


# --- interpolation -------------------------------------------------------------------------------------
def _analytic_trajectory(rate_hz=200.0, duration_s=20.0, t0_s=1000.0):
    """Constant velocity and constant yaw rate: linear and slerp interpolation are exact."""
    t = t0_s + np.arange(int(duration_s * rate_hz) + 1) / rate_hz
    velocity_m_s = np.array([1.3, -0.4, 0.05])
    start_m = np.array([12.0, -7.0, 3.0])
    yaw_rate_rad_s = 0.35

    def truth(times):
        xyz = start_m + (times - t0_s)[:, None] * velocity_m_s
        yaw = -1.0 + yaw_rate_rad_s * (times - t0_s)
        return xyz, yaw

    xyz, yaw = truth(t)
    rpy = np.column_stack([np.full_like(t, 2.0), np.full_like(t, -1.5), np.rad2deg(yaw)])
    return Trajectory.from_rpy(t, xyz, rpy), truth


def test_interpolation_recovers_constant_velocity_and_yaw_rate():
    traj, truth = _analytic_trajectory()
    rng = np.random.default_rng(3)
    times = rng.uniform(*traj.span_s, 20_000)
    xyz, rot = traj.interpolate(times)
    xyz_true, yaw_true = truth(times)
    np.testing.assert_allclose(xyz, xyz_true, rtol=0, atol=1e-9)
    expected = Rotation.from_euler(
        "ZYX", np.column_stack([yaw_true, np.full_like(times, np.deg2rad(-1.5)), np.full_like(times, np.deg2rad(2.0))])
    )
    assert np.max((rot.inv() * expected).magnitude()) < 1e-9


def test_slerp_halfway_between_yaw_10_and_30_is_20():
    traj = Trajectory.from_rpy([0.0, 1.0], np.zeros((2, 3)), [[0.0, 0.0, 10.0], [0.0, 0.0, 30.0]])
    _, rot = traj.interpolate(np.array([0.5]))
    np.testing.assert_allclose(rpy_deg_from_rotation(rot)[0], [0.0, 0.0, 20.0], atol=1e-12)


def test_slerp_takes_the_short_way_across_plus_minus_180():
    traj = Trajectory.from_rpy([0.0, 1.0], np.zeros((2, 3)), [[0.0, 0.0, 170.0], [0.0, 0.0, -170.0]])
    _, rot = traj.interpolate(np.array([0.5]))
    assert abs(abs(rpy_deg_from_rotation(rot)[0, 2]) - 180.0) < 1e-9


def test_slerp_quats_matches_scipy_slerp_also_for_sign_flipped_quaternions():
    rng = np.random.default_rng(4)
    qa = Rotation.random(300, rng=rng).as_quat()
    qb = Rotation.random(300, rng=rng).as_quat()
    qb[::2] *= -1.0  # q and −q are one rotation
    w = rng.random(300)
    ours = slerp_quats(qa, qb, w)
    for i in range(300):
        ref = Slerp([0.0, 1.0], Rotation.from_quat([qa[i], qb[i]]))([w[i]])
        assert (ours[i].inv() * ref[0]).magnitude() < 1e-12


def test_slerp_quats_of_identical_rotations_is_that_rotation():
    q = Rotation.from_euler("z", [[0.3], [1.0]]).as_quat()
    np.testing.assert_allclose(slerp_quats(q, q, np.array([0.25, 0.75])).as_quat(), q, atol=1e-15)


@pytest.mark.parametrize("times", [[999.0], [1000.5, 1021.0], [np.nan]])
def test_interpolation_outside_the_span_names_the_span(times):
    traj, _ = _analytic_trajectory(duration_s=20.0, t0_s=1000.0)
    with pytest.raises(InputFormatError, match=r"outside the trajectory span 1000\.000–1020\.000 s"):
        traj.interpolate(np.array(times))


def test_interpolation_at_a_scalar_time_and_at_no_time():
    traj, truth = _analytic_trajectory()
    xyz, rot = traj.interpolate(1001.25)
    np.testing.assert_allclose(xyz, truth(np.array([1001.25]))[0], atol=1e-9)
    xyz, rot = traj.interpolate(np.array([]))
    assert xyz.shape == (0, 3) and len(rot) == 0


def test_vectorized_interpolation_of_two_million_times_runs():
    traj, _ = _analytic_trajectory(duration_s=60.0)
    times = np.sort(np.random.default_rng(5).uniform(*traj.span_s, 2_000_000))
    xyz, rot = traj.interpolate(times)
    assert xyz.shape == (2_000_000, 3) and len(rot) == 2_000_000


# --- the Trajectory container --------------------------------------------------------------------------
def test_trajectory_does_not_freeze_the_callers_arrays():
    t, xyz, q = np.arange(3.0), np.zeros((3, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))
    traj = Trajectory(t, xyz, q)
    xyz += 1.0  # still writable
    assert not traj.xyz_m.flags.writeable and np.all(traj.xyz_m == 0.0)


@pytest.mark.parametrize(
    "time_s, xyz, quat, words",
    [
        ([0.0, 1.0, 1.0], np.zeros((3, 3)), np.tile([0, 0, 0, 1.0], (3, 1)), "increase strictly"),
        ([0.0, np.nan, 2.0], np.zeros((3, 3)), np.tile([0, 0, 0, 1.0], (3, 1)), "time of sample 1 is not finite"),
        ([0.0, 1.0, 2.0], np.zeros((3, 3)), [[0, 0, 0, 1.0], [0, 0, 0, 0], [0, 0, 0, 1]], "sample 1 .* zero norm"),
        ([0.0], np.zeros((1, 3)), [[0, 0, 0, 1.0]], "at least 2 poses"),
    ],
)
def test_trajectory_rejects_invalid_samples(time_s, xyz, quat, words):
    with pytest.raises(InputFormatError, match=words):
        Trajectory(np.array(time_s), xyz, np.array(quat, float))


# --- reprojection --------------------------------------------------------------------------------------
def test_reprojection_equals_georeferencing_with_the_target_directly():
    rng = np.random.default_rng(6)
    t = np.arange(0.0, 10.0, 0.005)
    xyz_a = np.column_stack([np.sin(t), 0.5 * t, 0.1 * np.cos(t)])
    rpy_a = np.column_stack([3 * np.sin(t), 2 * np.cos(t), 20 * t])
    a = Trajectory.from_rpy(t, xyz_a, rpy_a, origin_m=[385000.0, 6790000.0, 100.0])
    b = Trajectory.from_rpy(
        t, xyz_a + [0.3, -0.2, 0.05] + 0.02 * np.sin(3 * t)[:, None], rpy_a + [0.5, -0.3, 1.0], origin_m=a.origin_m
    )
    times = rng.uniform(0.0, 9.99, 5000)
    body_points = rng.normal(scale=15.0, size=(5000, 3))
    with_a = transform_points(*a.interpolate(times), body_points)
    with_b = transform_points(*b.interpolate(times), body_points)
    np.testing.assert_allclose(reproject_points(with_a, times, a, b), with_b, atol=1e-9)


def test_reprojection_refuses_different_origins():
    a = Trajectory.from_rpy([0.0, 1.0], np.zeros((2, 3)), np.zeros((2, 3)))
    b = Trajectory.from_rpy([0.0, 1.0], np.zeros((2, 3)), np.zeros((2, 3)), origin_m=[100.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="same local origin"):
        reproject_points(np.zeros((1, 3)), np.array([0.5]), a, b)


# --- properties ----------------------------------------------------------------------------------------
@st.composite
def trajectories(draw):
    n = draw(st.integers(2, 25))
    steps = draw(st.lists(st.floats(1e-3, 10.0), min_size=n - 1, max_size=n - 1))
    t = draw(st.floats(0.0, 6e8)) + np.concatenate([[0.0], np.cumsum(steps)])
    xyz = np.array(draw(st.lists(st.tuples(*[st.floats(-500, 500)] * 3), min_size=n, max_size=n)))
    rpy = np.array(
        draw(
            st.lists(st.tuples(st.floats(-180, 180), st.floats(-90, 90), st.floats(-360, 360)), min_size=n, max_size=n)
        )
    )
    return Trajectory.from_rpy(t, xyz, rpy)


@settings(max_examples=60, deadline=None)
@given(trajectories())
def test_interpolation_at_sample_times_returns_the_samples(traj):
    xyz, rot = traj.interpolate(traj.time_s)
    np.testing.assert_allclose(xyz, traj.xyz_m, rtol=0, atol=1e-9)
    assert np.max((rot.inv() * traj.rotations).magnitude()) < 1e-9


@settings(max_examples=60, deadline=None)
@given(trajectories(), st.lists(st.floats(0.0, 1.0), min_size=1, max_size=20))
def test_interpolated_positions_lie_within_the_bracketing_samples(traj, fractions):
    t0, t1 = traj.span_s
    times = np.clip(t0 + np.array(fractions) * (t1 - t0), t0, t1)
    xyz, _ = traj.interpolate(times)
    i = np.clip(np.searchsorted(traj.time_s, times, side="right") - 1, 0, len(traj) - 2)
    low = np.minimum(traj.xyz_m[i], traj.xyz_m[i + 1]) - 1e-9
    high = np.maximum(traj.xyz_m[i], traj.xyz_m[i + 1]) + 1e-9
    assert np.all((xyz >= low) & (xyz <= high))


def _drifted_pair(t, drift_scale=1.0):
    """A trajectory and a corrected version of it, decimetres and tenths of a degree apart (times ``t``)."""
    xyz = np.column_stack([1.5 * t, 8 * np.sin(t / 9), 0.2 * np.sin(t)])
    rpy = np.column_stack([2 * np.sin(t / 3), 3 * np.cos(t / 5), 40 * np.sin(t / 20)])
    drift = np.column_stack([0.4 * np.sin(t / 11), 0.3 * np.cos(t / 7), 0.1 * np.sin(t / 5)])
    drpy = np.column_stack([0.02 * np.sin(t / 4), 0.02 * np.cos(t / 6), 0.3 * np.sin(t / 13)])
    return Trajectory.from_rpy(t, xyz, rpy), Trajectory.from_rpy(t, xyz + drift_scale * drift, rpy + drift_scale * drpy)


def test_correction_field_matches_exact_reprojection():
    """Linear interpolation of the correction between 200 Hz samples agrees with composing the two
    interpolated poses to well below a micrometre, for decimetre drifts and tenths of a degree."""
    from forestslam.geometry.pose import CorrectionField

    rng = np.random.default_rng(11)
    t = np.arange(0.0, 60.0, 0.005)
    source, target = _drifted_pair(t)
    xyz = source.xyz_m
    times = rng.uniform(t[0], t[-1], 20000)
    pos, rot = source.interpolate(times)
    points = pos + rot.apply(rng.normal(0, 25, (20000, 3)))  # scanned up to ~75 m away
    exact = reproject_points(points, times, source, target)
    fast = CorrectionField.between(source, target).apply(points, times)
    assert np.abs(fast - exact).max() < 1e-6
    # At the samples themselves the field is the correction exactly.
    at = CorrectionField.between(source, target).apply(xyz[:5] + 1.0, t[:5])
    np.testing.assert_allclose(at, reproject_points(xyz[:5] + 1.0, t[:5], source, target), atol=1e-9)


def test_correction_field_does_not_depend_on_the_order_of_the_points():
    """Sorted times (the interval search starts from the previous point's) and shuffled ones (binary
    search) give the same bits; uneven sample spacing, the first and last sample included."""
    from forestslam.geometry.pose import CorrectionField

    rng = np.random.default_rng(12)
    t = np.cumsum(rng.uniform(0.002, 0.008, 3000))
    field = CorrectionField.between(*_drifted_pair(t))
    times = np.sort(np.concatenate([rng.uniform(t[0], t[-1], 20000), t]))
    points = rng.normal(0, 30, (len(times), 3))
    moved = field.apply(points, times)
    order = rng.permutation(len(times))
    np.testing.assert_array_equal(field.apply(points[order], times[order]), moved[order])
    at_samples = np.isin(times, t)
    np.testing.assert_allclose(
        moved[at_samples], reproject_points(points[at_samples], times[at_samples], *_drifted_pair(t)), atol=1e-9
    )


def test_correction_field_leaves_points_outside_the_span_unchanged():
    from forestslam.geometry.pose import CorrectionField

    t = np.arange(10.0, 20.0, 0.005)
    field = CorrectionField.between(*_drifted_pair(t))
    points = np.arange(15.0).reshape(5, 3)
    times = np.array([9.999, np.nan, 15.0, 20.001, -np.inf])
    moved = field.apply(points, times)
    np.testing.assert_array_equal(moved[[0, 1, 3, 4]], points[[0, 1, 3, 4]])
    assert np.abs(moved[2] - points[2]).max() > 1e-3


def test_correction_field_tiny_rotations_use_the_series():
    """Corrections below 1e-4 rad take the series branch of Rodrigues' formula; still exact to 1e-9 m."""
    from forestslam.geometry.pose import CorrectionField

    rng = np.random.default_rng(13)
    t = np.arange(0.0, 30.0, 0.005)
    source, target = _drifted_pair(t, drift_scale=1e-4)
    field = CorrectionField.between(source, target)
    assert np.max(np.linalg.norm(field.rotvec, axis=1)) < 1e-4
    times = rng.uniform(t[0], t[-1], 5000)
    points = rng.normal(0, 30, (5000, 3))
    np.testing.assert_allclose(field.apply(points, times), reproject_points(points, times, source, target), atol=1e-9)


def test_correction_field_checks_shapes():
    from forestslam.geometry.pose import CorrectionField

    t = np.arange(0.0, 1.0, 0.005)
    field = CorrectionField.between(*_drifted_pair(t))
    with pytest.raises(ValueError, match=r"\(n, 3\) points and \(n,\) times"):
        field.apply(np.zeros((4, 3)), np.zeros(3))


def test_a_correction_found_on_a_thinned_trajectory_carries_to_every_sample():
    """What the coarse round relies on: the correction of a 10 Hz copy, applied to the 200 Hz poses,
    gives the corrected 200 Hz poses (exactly at the kept samples, to well under a millimetre between)."""
    from forestslam.geometry.pose import CorrectionField

    t = np.arange(0.0, 60.0, 0.005)
    sigma = np.column_stack([0.1 + 0.001 * t] * 3)
    source, target = _drifted_pair(t)
    source = Trajectory(source.time_s, source.xyz_m, source.quat_xyzw, sigma_xyz_m=sigma)
    thin = source.thinned(10.0)
    assert len(thin) == 601 and thin.time_s[-1] == t[-1]  # every 20th sample and the last
    assert thin.rate_hz == pytest.approx(10.0, rel=0.05)
    np.testing.assert_array_equal(thin.sigma_xyz_m, sigma[np.searchsorted(t, thin.time_s)])
    kept = np.searchsorted(t, thin.time_s)
    thin_target = Trajectory(thin.time_s, target.xyz_m[kept], target.quat_xyzw[kept])
    carried = CorrectionField.between(thin, thin_target).apply_to_trajectory(source)
    np.testing.assert_allclose(carried.xyz_m[kept], target.xyz_m[kept], atol=1e-9)
    assert np.abs(carried.xyz_m - target.xyz_m).max() < 1e-3
    angle = (carried.rotations * target.rotations.inv()).magnitude()
    assert np.degrees(angle).max() < 1e-3
    np.testing.assert_array_equal(carried.sigma_xyz_m, sigma)
