"""The pose graph: factor Jacobians against finite differences; a known injected drift is recovered."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from forestslam.backend.gnss_error import motion_model, smooth_error_transition
from forestslam.backend.graph import gtsam_poses, optimize
from forestslam.backend.landmarks import StemConstraints, centre_residuals, circle_residuals
from forestslam.config import GraphConfig
from forestslam.geometry.pose import Trajectory, rotation_from_rpy_deg


def _pose(rpy_deg, t):
    return gtsam.Pose3(gtsam.Rot3(rotation_from_rpy_deg(np.asarray(rpy_deg, float)).as_matrix()), np.asarray(t, float))


@pytest.mark.parametrize("lean_taper", [(0.0, 0.0, 0.0), (0.08, -0.05, -0.006)])
def test_circle_factor_jacobians_match_finite_differences(lean_taper):
    rng = np.random.default_rng(4)
    pose = _pose([2.0, -3.0, 40.0], [10.0, -4.0, 2.0])
    landmark = np.array([13.0, -1.0, 0.15, *lean_taper])
    p_body = rng.normal([2.0, 3.0, 1.2], 0.5, (25, 3))
    dz = rng.uniform(-0.3, 0.3, 25)  # heights above the landmark's reference, fixed from the input
    R, t = pose.rotation().matrix(), pose.translation()
    e0, J_pose, J_lm = circle_residuals(R, t, landmark, dz, p_body, True)
    h = 1e-6
    num_pose = np.empty_like(J_pose)
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        pp, pm = pose.retract(d), pose.retract(-d)
        ep = circle_residuals(pp.rotation().matrix(), pp.translation(), landmark, dz, p_body, False)[0]
        em = circle_residuals(pm.rotation().matrix(), pm.translation(), landmark, dz, p_body, False)[0]
        num_pose[:, k] = (ep - em) / (2 * h)
    num_lm = np.empty_like(J_lm)
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        num_lm[:, k] = (
            circle_residuals(R, t, landmark + d, dz, p_body, False)[0]
            - circle_residuals(R, t, landmark - d, dz, p_body, False)[0]
        ) / (2 * h)
    np.testing.assert_allclose(J_pose, num_pose, atol=1e-7)
    np.testing.assert_allclose(J_lm, num_lm, atol=1e-7)


def test_centre_factor_jacobians_match_finite_differences():
    rng = np.random.default_rng(5)
    poses = [_pose(rng.normal(0, 3, 3), rng.normal(0, 50, 3)) for _ in range(4)]
    R = np.array([p.rotation().matrix() for p in poses])
    t = np.array([p.translation() for p in poses])
    lm = np.column_stack([rng.normal(0, 50, (4, 2)), np.full(4, 0.12), rng.normal(0, 0.05, (4, 2)), np.full(4, -0.01)])
    c_body, dz = rng.normal(0, 5, (4, 3)), rng.uniform(-0.5, 0.5, 4)
    e0, J_pose, J_lm = centre_residuals(R, t, lm, dz, c_body)
    h = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        pp = [p.retract(d) for p in poses]
        pm = [p.retract(-d) for p in poses]
        ep = centre_residuals(
            np.array([p.rotation().matrix() for p in pp]), np.array([p.translation() for p in pp]), lm, dz, c_body
        )[0]
        em = centre_residuals(
            np.array([p.rotation().matrix() for p in pm]), np.array([p.translation() for p in pm]), lm, dz, c_body
        )[0]
        np.testing.assert_allclose(J_pose[:, :, k], (ep - em) / (2 * h), atol=1e-6)
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        num = (centre_residuals(R, t, lm + d, dz, c_body)[0] - centre_residuals(R, t, lm - d, dz, c_body)[0]) / (2 * h)
        np.testing.assert_allclose(J_lm[:, :, k], num, atol=1e-7)


@pytest.mark.parametrize("h_s", [0.005, 1.0, 17.0])
def test_smooth_error_process_is_stationary_with_unit_variance(h_s):
    """Φ P Φᵀ + Q = P with Var(u) = 1: the prior neither grows nor shrinks the error over time."""
    from forestslam.backend.gnss_error import stationary_covariance

    P = stationary_covariance(30.0)
    phi, Q = smooth_error_transition(h_s, 30.0)
    assert P[0, 0] == pytest.approx(1.0)
    np.testing.assert_allclose(phi @ P @ phi.T + Q, P, rtol=1e-8, atol=1e-12)
    # Smooth: over a second the unexplained change is a small fraction of the spread.
    if h_s == 1.0:
        assert np.sqrt(Q[0, 0]) < 0.01


def _fit_circle(xy):
    from scipy.optimize import least_squares

    c0 = xy.mean(axis=0)
    return least_squares(lambda p: np.hypot(*(xy - p[:2]).T) - p[2], [*c0, 0.1]).x


def _synthetic_survey(rng):
    """Two passes (east along y=0, back west along y=12) past 8 stems at y=6, 200 Hz, 2 × 40 s.

    The navigation solution drifts by a smooth 0.35 m offset that differs between the passes.
    """
    rate = 200.0
    t = np.arange(0, 80.0, 1 / rate)
    x = np.where(t < 40, 1.0 * t, 40.0 - 1.0 * (t - 40))
    y = np.where(t < 40, 0.0, 12.0)
    yaw = np.where(t < 40, 0.0, 180.0)
    # A smooth U-turn would be more realistic; the chain does not care, only relative motion matters.
    xyz_true = np.column_stack([x, y, np.full_like(t, 2.0)])
    rpy = np.column_stack([np.zeros_like(t), np.zeros_like(t), yaw])
    truth = Trajectory.from_rpy(t, xyz_true, rpy)
    drift = np.column_stack(
        [0.35 * np.sin(2 * np.pi * t / 80.0), 0.25 * np.sin(2 * np.pi * t / 80.0 + 1.0), np.zeros_like(t)]
    )
    sigma = np.column_stack([np.full_like(t, 0.3)] * 2 + [np.full_like(t, 0.1)])
    sig_rpy = np.column_stack([np.full_like(t, 0.03)] * 2 + [np.full_like(t, 0.2)])
    nav = Trajectory.from_rpy(t, xyz_true + drift, rpy, sigma_xyz_m=sigma, sigma_rpy_deg=sig_rpy)
    stems = np.column_stack([np.linspace(5, 35, 8), np.full(8, 6.0)])
    radius = rng.uniform(0.1, 0.2, 8)
    nodes, lms, pts, offsets = [], [], [], [0]
    for j, (c, r) in enumerate(zip(stems, radius)):
        for pass_y, t_pass in ((0.0, c[0] / 1.0), (12.0, 40 + (40 - c[0]))):
            node = int(round(t_pass * rate))
            facing = np.arctan2(pass_y - c[1], 0.0)
            ang = facing + rng.uniform(-1.0, 1.0, 60)
            world = np.column_stack([c[0] + r * np.cos(ang), c[1] + r * np.sin(ang), rng.uniform(3.0, 3.5, 60)])
            world[:, :2] += rng.normal(0, 0.005, (60, 2))
            Rt = truth.rotations[node].as_matrix()
            p_body = (world - truth.xyz_m[node]) @ Rt  # what the scanner measured
            nodes.append(node)
            lms.append(j)
            pts.append(p_body)
            offsets.append(offsets[-1] + 60)
    nodes = np.array(nodes)
    # Landmark start: the mean of the observations' own circle fits, as the drifting trajectory places them.
    init = np.zeros((8, 6))
    for j in range(8):
        fits = []
        for o in np.flatnonzero(np.array(lms) == j):
            w = pts[o] @ nav.rotations[nodes[o]].as_matrix().T + nav.xyz_m[nodes[o]]
            fits.append(_fit_circle(w[:, :2]))
        init[j, :3] = np.mean(fits, axis=0)
    centres = []
    for o, p in enumerate(pts):
        cx, cy, _ = _fit_circle(p[:, :2] @ np.eye(2))  # body frame: circle fit in the body xy plane
        centres.append([cx, cy, p[:, 2].mean()])
    constraints = StemConstraints(
        nodes, np.array(lms), np.array(offsets), np.concatenate(pts), init, np.full(8, 3.25), np.array(centres)
    )
    return truth, nav, constraints, stems, radius


@pytest.mark.parametrize("gnss_error_model", ["independent", "smooth"])
def test_small_graph_recovers_injected_drift(gnss_error_model):
    rng = np.random.default_rng(1)
    truth, nav, constraints, stems, radius = _synthetic_survey(rng)
    cfg = dataclasses.replace(GraphConfig(), gnss_error_model=gnss_error_model)
    # Coarse round on the observations' circle centres (passes 0.7 m apart), then circularity rounds.
    result = optimize(nav, constraints, cfg, kernel_m=0.5, coarse=True)
    for kernel in (0.2, 0.05):
        result = optimize(nav, constraints, cfg, gtsam_poses(result.trajectory), result.landmarks, kernel_m=kernel)
    nodes = constraints.node
    before = nav.xyz_m[nodes, :2] - truth.xyz_m[nodes, :2]
    after = result.trajectory.xyz_m[nodes, :2] - truth.xyz_m[nodes, :2]
    # The relative error between the two passes over each stem is what stems observe.
    pairs = nodes.reshape(-1, 2)
    rel_before = np.hypot(*(before[0::2] - before[1::2]).T)
    rel_after = np.hypot(*(after[0::2] - after[1::2]).T)
    assert pairs.shape == (8, 2)
    assert rel_after.mean() < 0.05 * rel_before.mean()
    assert rel_after.max() < 0.02
    assert np.abs(result.landmarks[:, 2] - radius).max() < 0.01
    assert result.stats["final_error"] < result.stats["initial_error"]
    # Smooth correction: no step between consecutive samples beyond what the chain allows.
    step = np.linalg.norm(np.diff(result.trajectory.xyz_m - nav.xyz_m, axis=0), axis=1)
    # (but at the synthetic U-turn, a 12 m jump in one sample, where a heading correction moves the far end)
    teleport = np.flatnonzero(np.abs(np.diff(nav.xyz_m[:, 1])) > 1.0)
    assert np.delete(step, teleport).max() < 0.005


def test_motion_model_comes_from_sigma_columns_or_config():
    rng = np.random.default_rng(1)
    _, nav, _, _, _ = _synthetic_survey(rng)
    m = motion_model(nav, GraphConfig())
    assert m.position_m_per_sqrt_s == pytest.approx(0.3 / np.sqrt(GraphConfig().correlation_time_s), rel=1e-6)
    assert "1-sigma" in m.source
    m2 = motion_model(nav, dataclasses.replace(GraphConfig(), position_random_walk_m_per_sqrt_s=0.02))
    assert m2.position_m_per_sqrt_s == 0.02 and m2.source == "configured"
    # motion_stiffness > 1 is a stiffer chain: a smaller density.
    stiff = motion_model(nav, dataclasses.replace(GraphConfig(), motion_stiffness=2.0))
    assert stiff.position_m_per_sqrt_s == pytest.approx(m.position_m_per_sqrt_s / 2, rel=1e-9)


def test_stand_placement_is_the_marginal_of_the_mean_pose_in_world_axes():
    """Four poses held only by their own priors: the mean's 1-σ is each pose's over √4, in world axes."""
    from gtsam.symbol_shorthand import X

    from forestslam.backend.graph import stand_placement

    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    # Body x points north (heading 90°): a body-x sigma is a world-y sigma.
    sig_body = np.array([0.01, 0.01, 0.004, 0.10, 0.20, 0.3])  # [ω (rad), v (m)]
    for i in range(4):
        pose = _pose([0.0, 0.0, 90.0], [10.0 * i, 5.0, 1.0])
        values.insert(X(i), pose)
        graph.add(gtsam.PriorFactorPose3(X(i), pose, gtsam.noiseModel.Diagonal.Sigmas(sig_body)))
    out = stand_placement(gtsam, graph, values, np.arange(4))
    np.testing.assert_allclose(out["shift_sigma_m"], [0.20 / 2, 0.10 / 2], atol=1e-4)
    assert out["turn_sigma_deg"] == pytest.approx(np.degrees(0.004 / 2), abs=1e-4)
