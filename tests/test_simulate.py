"""The simulator's physics against its own exact geometry, and its files as a field campaign's."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.optimize import least_squares

from forestslam.errors import ConfigError
from forestslam.simulate import load_scene, save_survey, simulate_survey, stem_passes, true_terrain
from forestslam.simulate.forest import stem_surface_residual_m
from forestslam.simulate.scanner import GROUND, STEM, build_ray_scene, cast_beams
from forestslam.simulate.survey import simulation_bounds_m


@pytest.fixture(scope="module")
def tiny_scene(shrunk_sample):
    """The shipped sample scene shrunk to a 22 × 18 m plot: seconds to simulate, physics unchanged."""
    return shrunk_sample("tiny")


@pytest.fixture(scope="module")
def survey(simulated):
    return simulated("tiny", 11)


def test_same_seed_same_survey_other_seed_other(survey, tiny_scene):
    again = simulate_survey(tiny_scene, seed=11)
    np.testing.assert_array_equal(again.xyz_m, survey.xyz_m)
    np.testing.assert_array_equal(again.gps_time_s, survey.gps_time_s)
    other = simulate_survey(tiny_scene, seed=12)
    assert other.xyz_m.shape != survey.xyz_m.shape or not np.allclose(other.xyz_m, survey.xyz_m)


def test_stem_points_lie_on_true_surface_within_3x_range_noise(survey):
    sigma = survey.scene.scanner.range_noise_m
    f = survey.fields
    idx = np.flatnonzero(f["truth_class"] == STEM)
    assert len(idx) > 1000
    residual = stem_surface_residual_m(survey.stand, f["truth_tree"][idx], survey.true_xyz_m(idx))
    assert np.mean(np.abs(residual) <= 3 * sigma) > 0.99
    # Range noise along the beam, seen across the surface: spread near sigma, no bias.
    assert abs(np.median(residual)) < 0.2 * sigma
    assert 0.4 * sigma < np.std(residual[np.abs(residual) < 5 * sigma]) < 1.2 * sigma


def test_ground_points_lie_on_true_terrain(survey):
    sigma = survey.scene.scanner.range_noise_m
    idx = np.flatnonzero(survey.fields["truth_class"] == GROUND)
    p = survey.true_xyz_m(idx)
    dz = p[:, 2] - survey.terrain.height(p[:, 0], p[:, 1])
    assert np.mean(np.abs(dz) <= 3 * sigma + 1e-3) > 0.99
    # The terrain can be rebuilt from the scene and seed alone (what benchmarks use as truth).
    rebuilt = true_terrain(survey.scene, survey.seed)
    np.testing.assert_array_equal(rebuilt.heights_m, survey.terrain.heights_m)


def _fit_circle(xy):
    c0 = xy.mean(axis=0)
    r0 = np.mean(np.hypot(*(xy - c0).T))
    res = least_squares(lambda p: np.hypot(*(xy - p[:2]).T) - p[2], [*c0, r0])
    return res.x


def test_double_stem_offset_matches_injected_error(survey):
    """Two passes over one stem: their circle centres differ by the injected error difference."""
    passes = stem_passes(survey, min_points=60)
    t_nav = survey.navigation.time_s
    dxyz = survey.injected_error["dxyz_m"]
    by_tree: dict[int, list] = {}
    for tree, idx in passes:
        centre = _fit_circle(survey.xyz_m[idx, :2])[:2]
        true_centre = _fit_circle(survey.true_xyz_m(idx)[:, :2])[:2]
        t_mid = np.median(survey.gps_time_s[idx])
        injected = np.array([np.interp(t_mid, t_nav, dxyz[:, k]) for k in range(2)])
        by_tree.setdefault(tree, []).append((centre - true_centre, injected))
    pairs = [(a[0] - b[0], a[1] - b[1]) for v in by_tree.values() for i, a in enumerate(v) for b in v[i + 1 :]]
    assert len(pairs) >= 5
    observed = np.array([p[0] for p in pairs])
    injected = np.array([p[1] for p in pairs])
    # Heading and attitude errors add a few cm at 5-15 m range; position error dominates.
    assert np.median(np.hypot(*(observed - injected).T)) < 0.03
    assert np.median(np.hypot(*observed.T)) > 0.02  # the passes really disagree


def test_error_is_small_on_road_and_decimetres_under_canopy(survey):
    err = np.hypot(*survey.injected_error["dxyz_m"][:, :2].T)
    env = survey.injected_error["envelope"]
    assert err[:200].max() < 0.08  # the first second, on the open road
    assert env.max() > 0.5 and err.max() > 0.1
    sig = survey.navigation.sigma_xyz_m[:, 0]
    true_sig = 0.02 + (survey.scene.gnss.canopy_sigma_xy_m - 0.02) * env
    ratio = np.median(sig / true_sig)
    assert 0.5 < ratio < 2.0  # reported 1-sigma right in trend


def test_points_have_times_inside_trajectory_and_returns_are_consistent(survey):
    t0, t1 = survey.truth.span_s
    assert survey.gps_time_s.min() >= t0 and survey.gps_time_s.max() <= t1
    assert np.all(np.diff(survey.gps_time_s) >= 0)
    f = survey.fields
    assert np.all(f["return_number"] <= f["number_of_returns"])
    assert set(np.unique(f["number_of_returns"])) <= {1, 2}


def test_ray_casting_does_not_depend_on_chunking(survey):
    scene = survey.scene
    rs = build_ray_scene(survey.stand, survey.terrain, simulation_bounds_m(scene))
    rng = np.random.default_rng(0)
    n = 4000
    origins = np.column_stack([rng.uniform(0, 20, n), rng.uniform(0, 16, n), np.full(n, 2.0)])
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ids = np.arange(n, dtype=np.int64)
    kw = dict(seed=5, min_range_m=0.5, max_range_m=30.0, range_noise_m=0.01, second_return_probability=0.3)
    whole = cast_beams(rs, origins, d, ids, **kw)
    halves = [cast_beams(rs, origins[s], d[s], ids[s], **kw) for s in (slice(0, 1500), slice(1500, None))]
    for k in range(4):
        np.testing.assert_array_equal(whole[k], np.concatenate([h[k] for h in halves]))


def test_saved_survey_reads_back(survey, tmp_path):
    from forestslam.io.las_header import read_las_info
    from forestslam.io.las_read import read_points
    from forestslam.io.stems_table import read_reference_stems
    from forestslam.io.trajectory import read_trajectory

    paths = save_survey(tmp_path, survey)
    info = read_las_info(paths["survey.laz"])
    assert (info.version, info.point_format_id) == ("1.4", 6)
    assert info.gps_time_type == "adjusted_standard"
    assert info.crs_wkt is not None and "3067" in info.crs_wkt
    assert info.point_count == len(survey.gps_time_s)
    block = read_points(paths["survey.laz"], origin_m=survey.origin_m, fields=("truth_class", "intensity"))
    np.testing.assert_allclose(block.xyz_m, survey.xyz_m, atol=6e-4)  # mm storage
    np.testing.assert_array_equal(block.fields["truth_class"], survey.fields["truth_class"])
    nav = read_trajectory(paths["trajectory.csv"], origin_m=survey.origin_m)
    np.testing.assert_allclose(nav.xyz_m, survey.navigation.xyz_m, atol=1e-4)
    assert nav.sigma_xyz_m is not None
    truth = read_trajectory(paths["truth_trajectory.csv"], origin_m=survey.origin_m)
    np.testing.assert_allclose(truth.time_s, survey.truth.time_s, atol=1e-6)
    ref = read_reference_stems(paths["reference_stems.csv"], origin_m=survey.origin_m)
    np.testing.assert_allclose(ref.dbh_m, survey.reference["dbh"], atol=1e-4)


def test_reference_dbh_is_the_stem_diameter_at_1_3_m(survey):
    trees = survey.stand.trees
    np.testing.assert_allclose(2 * trees.radius_at(np.arange(len(trees)), np.full(len(trees), 1.3)), trees.dbh_m)


@pytest.mark.parametrize("name", ["sparse_pine", "dense_spruce", "sloped_mixed", "sample"])
def test_shipped_scenes_load(name):
    scene = load_scene(name)
    assert scene.name == name


def test_scene_errors_name_the_key(tmp_path):
    with pytest.raises(ConfigError, match="unknown scene 'nope'"):
        load_scene("nope")
    bad = tmp_path / "bad.toml"
    bad.write_text("[stand]\ndensity_per_ha = -3\n")
    with pytest.raises(ConfigError, match=r"stand\.density_per_ha = -3"):
        load_scene(bad)
    bad.write_text("[stand]\ndensity = 3\n")
    with pytest.raises(ConfigError, match=r"unknown key stand\.density"):
        load_scene(bad)


def test_a_plot_with_no_room_for_a_tree_is_refused_by_name():
    scene = load_scene("sparse_pine")
    tiny = dataclasses.replace(scene, plot=dataclasses.replace(scene.plot, size_x_m=8.0, size_y_m=6.0))
    with pytest.raises(ConfigError, match=r"a 8 x 6 m plot at 500 stems/ha holds no tree"):
        simulate_survey(tiny, seed=1)
