"""The simulator's three scanner geometries: beams exactly as their parameters say, and the presets."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from forestslam.cli import main
from forestslam.errors import ConfigError
from forestslam.simulate import load_scene, scanner_names, simulate_survey, with_scanner
from forestslam.simulate.scanner import STEM
from forestslam.simulate.scene import ScannerSection
from forestslam.simulate.survey import _beams, scanner_beams, scanner_mount_rotation

T0 = 1_000.0  # any start time


def spinning_scene(**scanner):
    scene = with_scanner(load_scene("sample"), "backpack_spinning")
    return dataclasses.replace(scene, scanner=dataclasses.replace(scene.scanner, **scanner))


def test_spinning_beams_have_the_elevations_and_azimuth_step_the_parameters_say():
    scene = spinning_scene()
    t, dirs, ids = scanner_beams(scene, T0, T0 + 0.1, T0)  # one turn: 10 Hz
    assert len(t) == 1800 * 16
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)
    d = dirs.reshape(1800, 16, 3)  # (firing, channel, xyz)
    elevation_deg = np.degrees(np.arcsin(d[..., 2]))
    np.testing.assert_allclose(elevation_deg, np.broadcast_to(np.linspace(-15.0, 15.0, 16), (1800, 16)), atol=1e-9)
    np.testing.assert_allclose(np.diff(elevation_deg[0]), 2.0, atol=1e-9)
    azimuth_deg = np.degrees(np.unwrap(np.arctan2(d[:, 0, 1], d[:, 0, 0])))
    np.testing.assert_allclose(azimuth_deg, np.arange(1800) * 0.2, atol=1e-9)
    np.testing.assert_allclose(
        np.degrees(np.arctan2(d[..., 1], d[..., 0])) % 360.0,
        np.broadcast_to((np.arange(1800) * 0.2)[:, None], (1800, 16)),
        atol=1e-9,
    )


def test_spinning_firing_times_ids_and_blind_sector():
    scene = spinning_scene(blind_sector_deg=60.0)
    t, dirs, ids = scanner_beams(scene, T0, T0 + 0.5, T0)  # five turns
    n_firings = 5 * 1500  # 1800 azimuths less 300 in the 60° sector
    assert len(t) == n_firings * 16
    assert len(np.unique(ids)) == len(ids) and np.all(np.diff(ids) > 0)
    tf = t.reshape(n_firings, 16)
    assert np.all(tf == tf[:, :1])  # all channels of a firing at its time
    assert np.all(np.diff(tf[:, 0]) > 0)  # firings in time order, within and across turns
    turn = tf[:1500, 0]
    np.testing.assert_allclose(np.diff(turn[:100]), 0.1 / 1800, rtol=1e-6)  # 0.2° of a 0.1 s turn apart
    azimuth_deg = np.degrees(np.arctan2(dirs[::16, 1], dirs[::16, 0])) % 360.0
    assert np.all((azimuth_deg < 150.0 - 1e-9) | (azimuth_deg >= 210.0 - 1e-9))
    turn_index = np.repeat(np.arange(5), 1500)
    np.testing.assert_allclose(tf[:, 0], T0 + (turn_index + azimuth_deg / 360.0) / 10.0, rtol=0, atol=1e-9)
    # Chunking by time gives the same beams.
    parts = [scanner_beams(scene, a, b, T0) for a, b in ((T0, T0 + 0.2), (T0 + 0.2, T0 + 0.5))]
    for whole, split in zip((t, dirs, ids), zip(*parts)):
        np.testing.assert_array_equal(whole, np.concatenate(split))


def _beams_before_issue_13(sc: ScannerSection, t_from: float, t_to: float, t_first: float):
    """The profiler's beam generator as it was when it was the only scanner (kept to pin it)."""
    k0 = int(np.ceil((t_from - t_first) * sc.profile_rate_hz - 1e-9))
    k1 = int(np.ceil((t_to - t_first) * sc.profile_rate_hz - 1e-9))
    n_per = int(round(360.0 / sc.angular_step_deg))
    phi_deg = np.arange(n_per) * sc.angular_step_deg
    visible = np.abs(((phi_deg - 270.0) + 180.0) % 360.0 - 180.0) > sc.blind_sector_deg / 2
    j = np.flatnonzero(visible)
    k = np.arange(k0, k1)
    t = t_first + (k[:, None] + phi_deg[j][None, :] / 360.0) / sc.profile_rate_hz
    ids = k[:, None] * n_per + j[None, :]
    phi = np.broadcast_to(np.radians(phi_deg[j]), t.shape).ravel()
    return t.ravel(), np.column_stack([np.zeros_like(phi), np.cos(phi), np.sin(phi)]), ids.ravel().astype(np.int64)


@pytest.mark.parametrize("name", ["sample", "sparse_pine", "sloped_mixed"])
def test_profiler_default_is_unchanged(name):
    scene = load_scene(name)
    assert scene.scanner.kind == "profiler"
    expected = _beams_before_issue_13(scene.scanner, T0 + 2.0, T0 + 7.0, T0)
    got = scanner_beams(scene, T0 + 2.0, T0 + 7.0, T0)
    for a, b in zip(got, expected):
        np.testing.assert_array_equal(a, b)
    t, phi, ids = _beams(scene, T0 + 2.0, T0 + 7.0, T0)  # the profiler's own generator, untouched
    np.testing.assert_array_equal(t, expected[0])
    np.testing.assert_array_equal(ids, expected[2])
    np.testing.assert_array_equal(np.column_stack([np.zeros_like(phi), np.cos(phi), np.sin(phi)]), expected[1])
    assert len(got[0]) == 5 * 50 * 599  # 720 angles at 0.5°, less the closed 60° sector at nadir (121)
    assert got[2][:3].tolist() == [100 * 720, 100 * 720 + 1, 100 * 720 + 2] and got[0][0] == T0 + 2.0


def test_profiler_preset_is_the_default_scanner():
    scene = load_scene("sparse_pine")  # a scene without its own [scanner]
    assert with_scanner(scene, "profiler") == dataclasses.replace(
        scene, scanner=dataclasses.replace(scene.scanner, preset="profiler")
    )
    assert dataclasses.replace(with_scanner(scene, "profiler").scanner, preset="") == ScannerSection()


def test_tilted_profiler_scan_plane_normal_is_what_the_mount_angles_say():
    scene = with_scanner(load_scene("sparse_pine"), "tilted_profiler")
    sc = scene.scanner
    assert (sc.mount_yaw_deg, sc.mount_pitch_deg) == (-25.0, 10.0)
    _, dir_scanner, _ = scanner_beams(scene, T0, T0 + 0.5 / sc.profile_rate_hz, T0)  # one profile
    assert len(dir_scanner) == 599  # 300° at 0.5° (the sector edges both blind)
    dir_body = scanner_mount_rotation(sc).apply(dir_scanner)
    normal = np.linalg.svd(dir_body)[2][-1]
    normal *= np.sign(normal[0])
    yaw, tilt = np.radians(25.0), np.radians(10.0)
    expected = np.array([np.cos(tilt) * np.cos(yaw), -np.cos(tilt) * np.sin(yaw), -np.sin(tilt)])
    np.testing.assert_allclose(normal, expected, atol=1e-12)
    np.testing.assert_allclose(dir_body @ expected, 0.0, atol=1e-12)
    # Yawed 25° to the right, tilted 10°: the beam straight up leans 10° forward-right.
    up = scanner_mount_rotation(sc).apply([0.0, 0.0, 1.0])
    np.testing.assert_allclose(np.degrees(np.arccos(up[2])), 10.0, atol=1e-9)
    # Height above ground: body origin plus the lever arm.
    assert scene.platform.sensor_height_m + sc.lever_arm_m[2] == pytest.approx(2.0)


def test_unknown_scanner_is_a_config_error_listing_the_shipped_ones():
    with pytest.raises(
        ConfigError, match="unknown scanner 'velodyne'; shipped scanners: backpack_spinning, profiler, tilted_profiler"
    ):
        with_scanner(load_scene("sample"), "velodyne")


def test_bad_presets_and_parameters_name_the_file_and_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[scanner]\nkind = "spinning"\nbeams = 0\n')
    with pytest.raises(ConfigError, match=r"bad\.toml: scanner\.beams = 0 1 is out of range"):
        with_scanner(load_scene("sample"), bad)
    bad.write_text('[scanner]\nkind = "helical"\n')
    with pytest.raises(ConfigError, match=r"scanner\.kind = 'helical' is not one of 'profiler', 'spinning'"):
        with_scanner(load_scene("sample"), bad)
    bad.write_text('[scanner]\nkind = "spinning"\n[gnss]\nopen_sigma_xy_m = 0.1\n')
    with pytest.raises(ConfigError, match=r"unknown table \[gnss\]"):
        with_scanner(load_scene("sample"), bad)
    with pytest.raises(ConfigError, match=r"azimuth_step_deg = 0\.7 deg must divide 360"):
        ScannerSection(kind="spinning", azimuth_step_deg=0.7)
    with pytest.raises(ConfigError, match=r"elevation_min_deg = 5\.0 deg must be below .*elevation_max_deg = -5\.0"):
        ScannerSection(kind="spinning", elevation_min_deg=5.0, elevation_max_deg=-5.0)


@pytest.mark.parametrize("name", ["profiler", "tilted_profiler", "backpack_spinning"])
def test_each_preset_loads_and_validates(name):
    assert scanner_names() == ["backpack_spinning", "profiler", "tilted_profiler"]
    for scene_name in ("sample", "sloped_mixed", "dense_spruce"):
        scene = with_scanner(load_scene(scene_name), name)
        assert scene.scanner.preset == name
        assert scene.stand == load_scene(scene_name).stand  # the scanner changes, not the forest
    sc, pf = scene.scanner, scene.platform
    height_m = pf.sensor_height_m + sc.lever_arm_m[2]
    if name == "backpack_spinning":
        assert (sc.kind, sc.beams, sc.elevation_min_deg, sc.elevation_max_deg) == ("spinning", 16, -15.0, 15.0)
        assert (sc.rotation_rate_hz, sc.azimuth_step_deg, sc.max_range_m) == (10.0, 0.2, 100.0)
        assert (pf.kind, pf.speed_mps, pf.lane_count, pf.road_length_m) == ("backpack", 1.2, 2, 25.0)
        assert height_m == pytest.approx(1.8)
    else:
        assert (sc.kind, sc.profile_rate_hz, sc.angular_step_deg, sc.blind_sector_deg) == ("profiler", 50.0, 0.5, 60.0)
        assert sc.max_range_m == (35.0 if name == "tilted_profiler" else 60.0)


def test_spinning_survey_points_carry_their_firing_times():
    """A tiny spinning survey (2° azimuth steps and 12 m range to stay fast): every point's time is one
    of its firing times, stems are hit from 1 to 4 m up, all within range of the scanner."""
    s = spinning_scene(azimuth_step_deg=2.0, max_range_m=12.0)
    s = dataclasses.replace(
        s,
        plot=dataclasses.replace(s.plot, size_x_m=10.0, size_y_m=8.0),
        platform=dataclasses.replace(s.platform, lane_count=1, road_length_m=2.0, road_offset_m=2.0),
    )
    survey = simulate_survey(s, seed=3)
    t = survey.gps_time_s
    assert np.all(np.diff(t) >= 0)
    t0, t1 = survey.truth.span_s
    firing_times = np.unique(scanner_beams(survey.scene, t0, t1, t0)[0])
    assert np.all(np.isin(t, firing_times))  # exactly, not the turn's time
    assert len(np.unique(t)) > 0.5 * len(firing_times)
    f = survey.fields
    stem = f["truth_class"] == STEM
    assert stem.sum() > 1000
    idx = np.flatnonzero(stem)
    h = survey.true_xyz_m(idx)[:, 2] - survey.stand.trees.base_z_m[f["truth_tree"][idx]]
    assert h.min() < 1.0 and h.max() > 4.0
    xyz, rot = survey.truth.interpolate(t)
    scanner_xyz = xyz + rot.apply(np.tile(np.asarray(s.scanner.lever_arm_m), (len(t), 1)))
    assert np.linalg.norm(survey.true_xyz_m() - scanner_xyz, axis=1).max() < 12.0 + 5 * s.scanner.range_noise_m


SMALL_SCENE = """
name = "small"
[plot]
size_x_m = 8.0
size_y_m = 6.0
[platform]
lane_count = 1
road_length_m = 2.0
road_offset_m = 2.0
"""


def test_cli_simulate_scanner_is_recorded_in_scene_json(tmp_path, capsys):
    scene = tmp_path / "small.toml"
    scene.write_text(SMALL_SCENE)
    out = tmp_path / "out"
    assert main(["simulate", str(out), "--scene", str(scene), "--seed", "2", "--scanner", "tilted_profiler"]) == 0
    assert "scanner tilted_profiler" in capsys.readouterr().out
    recorded = json.loads((out / "scene.json").read_text())["scene"]
    assert recorded["scanner"]["preset"] == "tilted_profiler"
    assert (recorded["scanner"]["mount_yaw_deg"], recorded["scanner"]["mount_pitch_deg"]) == (-25.0, 10.0)
    assert recorded["platform"]["sensor_height_m"] == 1.6
    assert main(["simulate", str(tmp_path / "other"), "--scene", str(scene), "--scanner", "velodyne"]) == 2
    assert "unknown scanner 'velodyne'" in capsys.readouterr().err
    assert not (tmp_path / "other").exists()
