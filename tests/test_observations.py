"""Observations: passes split by time, one circle each, offset arcs kept apart, body frames exact."""

from __future__ import annotations

import dataclasses
import doctest

import numpy as np
import pytest

import forestslam.frontend.observations as observations_module
from forestslam.config import ObservationConfig, StemConfig, config_from_dict
from forestslam.errors import ConfigError
from forestslam.frontend.observations import build_observations
from forestslam.frontend.quality import RADIUS_PRIOR
from forestslam.frontend.slices import SlicePoints
from forestslam.geometry.clusters import split_by_time_gaps
from forestslam.geometry.pose import Trajectory


def pass_points(centre, radius, a0_deg, a1_deg, t0, rng, n=300, noise_m=0.003, duration_s=0.3):
    """One pass over a stem: an arc between two angles, 3.0–3.5 m above flat ground, over ~0.3 s."""
    a = np.radians(rng.uniform(a0_deg, a1_deg, n))
    z = rng.uniform(3.0, 3.5, n)
    r = radius + rng.normal(0, noise_m, n)
    xyz = np.column_stack([centre[0] + r * np.cos(a), centre[1] + r * np.sin(a), z])
    return xyz, t0 + np.sort(rng.uniform(0, duration_s, n))


def as_slice(parts) -> SlicePoints:
    xyz = np.concatenate([p[0] for p in parts])
    t = np.concatenate([p[1] for p in parts])
    return SlicePoints(xyz, t, xyz[:, 2].copy(), np.arange(len(xyz)) + 1000)


def straight_trajectory(t0=90.0, t1=230.0) -> Trajectory:
    t = np.linspace(t0, t1, 1401)
    xyz = np.column_stack([np.linspace(-20, 20, len(t)), np.full(len(t), -3.0), np.full(len(t), 2.0)])
    rpy = np.column_stack([np.full(len(t), 1.0), np.full(len(t), -2.0), np.linspace(80, 100, len(t))])
    return Trajectory.from_rpy(t, xyz, rpy, origin_m=np.array([385_000.0, 6_790_000.0, 100.0]))


def test_doctests():
    assert doctest.testmod(observations_module).failed == 0


def test_two_passes_offset_by_30cm_give_two_observations_with_their_own_centres():
    rng = np.random.default_rng(1)
    c_a, c_b = np.array([4.0, 2.0]), np.array([4.3, 2.0])  # the same tree, georeferenced 0.3 m apart
    parts = [pass_points(c_a, 0.12, -150, 0, 100.0, rng), pass_points(c_b, 0.12, 180, 330, 200.0, rng)]
    obs = build_observations(as_slice(parts), ObservationConfig(), StemConfig(), bands_m=((3.0, 3.5),))
    assert len(obs) == 2
    k_a, k_b = np.argsort(obs.t_mid_s)
    for k, c, t0 in ((k_a, c_a, 100.0), (k_b, c_b, 200.0)):
        assert np.hypot(*(obs.centre_xy_m[k] - c)) < 0.005
        assert abs(obs.radius_m[k] - 0.12) < 0.005
        assert t0 <= obs.t_start_s[k] < obs.t_end_s[k] <= t0 + 0.3
        assert 0.35 < obs.arc_fraction[k] < 0.5
        rows = obs.rows(k)
        assert np.all(np.abs(obs.gps_time_s[rows] - t0 - 0.15) <= 0.15)  # no point of the other pass
        assert obs.inlier[rows].mean() > 0.98
    assert obs.z_m == pytest.approx([3.25, 3.25])


def test_csr_layout_subsets_and_the_back_ends_body_frame_are_exact():
    from forestslam.backend.rounds import attach_observations, nearest_sample

    rng = np.random.default_rng(2)
    traj = straight_trajectory()
    parts = [
        pass_points(np.array([1.0, 5.0]), 0.15, 180, 360, 120.0, rng),
        pass_points(np.array([-6.0, 4.0]), 0.10, 200, 340, 150.0, rng),
        pass_points(np.array([1.2, 5.1]), 0.15, 0, 180, 210.0, rng),
    ]
    sl = as_slice(parts)
    points_origin = traj.origin_m + np.array([-100.0, 200.0, -100.0])  # another local origin than the trajectory's
    obs = build_observations(dataclasses.replace(sl, xyz_m=sl.xyz_m), trajectory=traj, origin_m=points_origin)
    assert len(obs) == 3
    np.testing.assert_array_equal(obs.offsets, np.concatenate([[0], np.cumsum(obs.n_points)]))
    np.testing.assert_array_equal(obs.observation_of_point, np.repeat(np.arange(3), obs.n_points))
    assert set(obs.point_index.tolist()) <= set(sl.index.tolist())
    np.testing.assert_allclose(obs.origin_m, points_origin)
    with pytest.raises(ValueError, match="read-only"):
        obs.xyz_m[0, 0] = 1.0
    # A subset keeps each observation with exactly its points.
    keep = np.array([True, False, True])
    sub = obs.subset(keep)
    assert len(sub) == 2 and sub.id.tolist() == [0, 1]
    for new, old in enumerate(np.flatnonzero(keep)):
        np.testing.assert_array_equal(sub.xyz_m[sub.rows(new)], obs.xyz_m[obs.rows(old)])
        assert sub.t_mid_s[new] == obs.t_mid_s[old] and sub.candidate_id[new] == obs.candidate_id[old]
    # The back-end holds each observation's inliers in the body frame of its nearest pose: p_body = Rᵀ (p − x).
    same = build_observations(sl, trajectory=traj, origin_m=traj.origin_m)
    att = attach_observations(same, traj)
    np.testing.assert_array_equal(att.node, nearest_sample(traj, same.t_mid_s))
    for k in range(len(same)):
        rows = same.rows(k)
        p = same.xyz_m[rows][same.inlier[rows]]
        x, R = traj.xyz_m[att.node[k]], traj.rotations[att.node[k]].as_matrix()
        np.testing.assert_allclose(att.points_body_m[att.offsets[k] : att.offsets[k + 1]], (p - x) @ R, atol=1e-9)


def test_a_sliver_of_a_pass_borrows_the_radius_of_the_better_pass():
    rng = np.random.default_rng(3)
    traj = straight_trajectory()
    good = pass_points(np.array([2.0, 1.0]), 0.14, 200, 340, 120.0, rng)
    # The second pass grazes the stem: 8 % of its circle, a free fit cannot tell its radius.
    sliver = pass_points(np.array([2.25, 1.1]), 0.14, 250, 279, 200.0, rng, n=40)
    obs = build_observations(as_slice([good, sliver]), trajectory=traj, origin_m=traj.origin_m)
    assert len(obs) == 2
    k = int(np.argmax(obs.t_mid_s))
    assert obs.quality[k] & RADIUS_PRIOR and not obs.quality[1 - k] & RADIUS_PRIOR
    assert obs.radius_m[k] == obs.radius_m[1 - k]
    assert np.hypot(*(obs.centre_xy_m[k] - [2.25, 1.1])) < 0.01


def test_neighbouring_stems_in_one_candidate_are_both_observed():
    rng = np.random.default_rng(4)
    parts = [
        pass_points(np.array([0.0, 0.0]), 0.10, 180, 330, 100.0, rng),
        pass_points(np.array([0.38, 0.05]), 0.08, 180, 330, 100.05, rng),
    ]
    obs = build_observations(as_slice(parts))
    assert len(obs) == 2 and len(set(obs.candidate_id.tolist())) == 1
    got = sorted(obs.centre_xy_m.tolist())
    np.testing.assert_allclose(got, [[0.0, 0.0], [0.38, 0.05]], atol=0.005)


def test_foliage_blob_and_missing_times_give_nothing():
    rng = np.random.default_rng(5)
    xyz = np.column_stack([rng.normal(0, 0.25, 1500), rng.normal(0, 0.25, 1500), rng.uniform(3.0, 3.5, 1500)])
    t = 100 + np.sort(rng.uniform(0, 0.5, 1500))
    assert len(build_observations(SlicePoints(xyz, t, xyz[:, 2].copy(), np.arange(1500)))) == 0
    with pytest.raises(ValueError, match="gps_time"):
        build_observations(SlicePoints(xyz, None, xyz[:, 2].copy(), np.arange(1500)))


def test_split_by_time_gaps():
    t = np.array([5.0, 0.0, 0.5, 9.0, 5.5, 1.4])
    assert [r.tolist() for r in split_by_time_gaps(t, 1.0)] == [[1, 2, 5], [0, 4], [3]]
    assert [r.tolist() for r in split_by_time_gaps(t, 0.4)] == [[1], [2], [5], [0], [4], [3]]


@pytest.mark.parametrize(
    "values, message",
    [
        ({"gap_s": 0.0}, "observations.gap_s"),
        ({"min_diameter_m": 0.5, "max_diameter_m": 0.2}, "observations.min_diameter_m"),
        ({"min_arc_fraction": 2.0}, "observations.min_arc_fraction"),
        ({"unknown": 1}, "unknown key observations.unknown"),
    ],
)
def test_config_rejects_bad_observation_keys(values, message):
    with pytest.raises(ConfigError, match=message):
        config_from_dict({"observations": values})


@pytest.mark.slow
def test_simulated_drifted_survey_every_pass_of_every_tree_is_observed(simulated):
    """A small drifted survey: trees seen on 2+ passes have an observation on each (truth via stem_passes)."""
    from forestslam.config import Config
    from forestslam.frontend import run_frontend_points
    from forestslam.simulate import stem_passes

    survey = simulated("observations", 11)
    fe = run_frontend_points(
        survey.xyz_m, survey.gps_time_s, Config(), trajectory=survey.navigation, origin_m=survey.origin_m
    )
    obs = fe.observations
    tree_of = np.where(survey.fields["truth_class"] == 2, survey.fields["truth_tree"], -1)
    by_tree: dict[int, list] = {}
    for tree, idx in stem_passes(survey):
        by_tree.setdefault(tree, []).append((survey.gps_time_s[idx].min(), survey.gps_time_s[idx].max()))
    seen = []
    for tree, windows in by_tree.items():
        if len(windows) < 2 or survey.stand.trees.dbh_m[tree] < 0.10:
            continue
        for t0, t1 in windows:
            hit = False
            for k in range(len(obs)):
                rows = obs.rows(k)
                owners = tree_of[obs.point_index[rows][obs.inlier[rows]]]
                if np.mean(owners == tree) > 0.5 and obs.t_start_s[k] <= t1 + 0.5 and obs.t_end_s[k] >= t0 - 0.5:
                    hit = True
                    break
            seen.append(hit)
    assert len(seen) >= 10
    assert np.mean(seen) > 0.9
