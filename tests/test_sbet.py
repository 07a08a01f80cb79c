"""SBET and smrmsg files, and their conversion to the project's map frame (issue 17).

The numbers are hand-computed truths: the byte layout read back with plain numpy and struct, the attitude
against explicit north-east-down matrices and the directions a heading must point, the meridian convergence
against its series and against the direction of a meridian on the map.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from pyproj import Transformer
from scipy.spatial.transform import Rotation

from forestslam.errors import ConfigError, InputFormatError, OutputError
from forestslam.geometry.pose import Trajectory
from forestslam.io import geodetic
from forestslam.io.sbet import (
    SBET_FIELDS,
    SBET_RECORD_BYTES,
    SMRMSG_FIELDS,
    SMRMSG_RECORD_BYTES,
    SbetRecords,
    SmrmsgRecords,
    read_sbet,
    read_smrmsg,
    write_sbet,
    write_smrmsg,
)
from forestslam.io.sbet_trajectory import (
    interpolate_smrmsg,
    read_sbet_trajectory,
    sbet_to_trajectory,
    trajectory_to_sbet,
    trajectory_to_smrmsg,
)

CRS = "EPSG:3067"  # ETRS89 / TM35FIN(E,N), central meridian 27°E
X0, Y0 = 385_000.0, 6_790_000.0
# Geographic position of (X0, Y0) and the convergence there, worked out by hand in the geodetic module's
# docstring: Δλ = −2.141843°, γ = Δλ·sin φ·(1 + Δλ²cos²φ(1 + 3η² + 2η⁴)/3) = −1.877608°.
LON0_DEG, LAT0_DEG = 24.858157, 61.227391
GAMMA0_DEG = -1.877608


def _rz(a_rad: float) -> np.ndarray:
    c, s = math.cos(a_rad), math.sin(a_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(a_rad: float) -> np.ndarray:
    c, s = math.cos(a_rad), math.sin(a_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rx(a_rad: float) -> np.ndarray:
    c, s = math.cos(a_rad), math.sin(a_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _sbet(n: int = 5, *, lat_deg: float = LAT0_DEG, lon_deg: float = LON0_DEG, **columns) -> SbetRecords:
    """n records 5 ms apart at one position, level, heading north, unless ``columns`` say otherwise."""
    values = {name: np.zeros(n) for name in SBET_FIELDS}
    values["time_s"] = 345_600.0 + 0.005 * np.arange(n)
    values["latitude_rad"] = np.full(n, math.radians(lat_deg))
    values["longitude_rad"] = np.full(n, math.radians(lon_deg))
    values["height_m"] = np.full(n, 150.0)
    for name, value in columns.items():
        values[name] = np.broadcast_to(np.asarray(value, dtype=np.float64), (n,))
    return SbetRecords(**values)


def _smrmsg(time_s, **columns) -> SmrmsgRecords:
    time_s = np.asarray(time_s, dtype=np.float64)
    values = {name: np.full(time_s.shape, 0.02) for name in SMRMSG_FIELDS}
    values["time_s"] = time_s
    for name in ("roll_rms_arcmin", "pitch_rms_arcmin", "heading_rms_arcmin"):
        values[name] = np.full(time_s.shape, 1.5)
    for name, value in columns.items():
        values[name] = np.broadcast_to(np.asarray(value, dtype=np.float64), time_s.shape)
    return SmrmsgRecords(**values)


def _synthetic_trajectory(n: int = 4000, seed: int = 17) -> Trajectory:
    """20 s at 200 Hz around (X0, Y0): a curving drive, attitudes over wide ranges, sigmas."""
    rng = np.random.default_rng(seed)
    t = 345_600.0 + 0.005 * np.arange(n)
    s = np.linspace(0.0, 1.0, n)
    xyz = np.column_stack([40.0 * np.sin(3.0 * s) + 0.3 * s, 60.0 * s, 132.0 + 2.0 * np.sin(5.0 * s)])
    rpy = np.column_stack([rng.uniform(-40, 40, n), rng.uniform(-70, 70, n), rng.uniform(-180, 180, n)])
    sigma_xyz = np.column_stack([rng.uniform(0.01, 0.2, n), rng.uniform(0.01, 0.2, n), rng.uniform(0.02, 0.3, n)])
    sigma_rpy = rng.uniform(0.003, 0.2, (n, 3))
    origin = np.array([X0 - 100.0, Y0 - 100.0, 100.0])
    return Trajectory.from_rpy(
        t, xyz + [X0, Y0, 0.0] - origin, rpy, origin_m=origin, sigma_xyz_m=sigma_xyz, sigma_rpy_deg=sigma_rpy
    )


def _angle_between_deg(a: Rotation, b: Rotation) -> np.ndarray:
    return np.degrees((a * b.inv()).magnitude())


# --- byte layout ---------------------------------------------------------------------------------------------
def test_sbet_byte_layout_is_17_little_endian_float64_per_record_in_field_order(tmp_path):
    n = 3
    # Every field a value of its own: 1000·(field + 1) + record, scaled so that angles stay radians.
    columns = {name: (k + 1) * 1e-3 + 1e-5 * np.arange(n) for k, name in enumerate(SBET_FIELDS)}
    columns["time_s"] = 345_600.0 + np.arange(n)
    records = SbetRecords(**columns)
    path = write_sbet(tmp_path / "sbet_test.out", records)
    raw = path.read_bytes()
    assert SBET_RECORD_BYTES == 136 and len(raw) == 136 * n
    first = struct.unpack("<17d", raw[:136])
    assert first[0] == 345_600.0  # time
    assert first[1] == columns["latitude_rad"][0] and first[2] == columns["longitude_rad"][0]
    assert first[3] == columns["height_m"][0]
    assert first[9] == columns["heading_rad"][0] and first[10] == columns["wander_angle_rad"][0]
    assert first[16] == columns["angular_rate_z_radps"][0]
    table = np.fromfile(path, dtype="<f8").reshape(n, 17)
    for k, name in enumerate(SBET_FIELDS):
        np.testing.assert_array_equal(table[:, k], columns[name], err_msg=name)
    back = read_sbet(path)
    for name in SBET_FIELDS:
        np.testing.assert_array_equal(getattr(back, name), columns[name], err_msg=name)
    assert back.source == str(path) and len(back) == n


def test_sbet_field_order_is_the_documented_one():
    assert SBET_FIELDS == (
        "time_s",
        "latitude_rad",
        "longitude_rad",
        "height_m",
        "velocity_x_mps",
        "velocity_y_mps",
        "velocity_z_mps",
        "roll_rad",
        "pitch_rad",
        "heading_rad",
        "wander_angle_rad",
        "acceleration_x_mps2",
        "acceleration_y_mps2",
        "acceleration_z_mps2",
        "angular_rate_x_radps",
        "angular_rate_y_radps",
        "angular_rate_z_radps",
    )


def test_smrmsg_byte_layout_is_10_little_endian_float64_per_record(tmp_path):
    t = 345_600.0 + np.arange(4.0)
    records = _smrmsg(t, north_rms_m=0.031, east_rms_m=0.012, down_rms_m=0.05, heading_rms_arcmin=4.5)
    path = write_smrmsg(tmp_path / "smrmsg_test.out", records)
    raw = path.read_bytes()
    assert SMRMSG_RECORD_BYTES == 80 and len(raw) == 80 * 4
    assert struct.unpack("<10d", raw[80:160]) == (345_601.0, 0.031, 0.012, 0.05, 0.02, 0.02, 0.02, 1.5, 1.5, 4.5)
    back = read_smrmsg(path)
    np.testing.assert_array_equal(back.as_array(), records.as_array())


# --- attitude: NED (x forward, y right, z down) to the project's ENU body→map ---------------------------------
@pytest.mark.parametrize(
    "heading_deg, forward",
    [(0.0, (0, 1, 0)), (90.0, (1, 0, 0)), (180.0, (0, -1, 0)), (270.0, (-1, 0, 0)), (45.0, (0.5**0.5, 0.5**0.5, 0))],
)
def test_true_heading_points_the_forward_axis_where_a_compass_says(heading_deg, forward):
    rotation = geodetic.map_rotation_from_ned(0.0, 0.0, math.radians(heading_deg), 0.0)
    np.testing.assert_allclose(rotation.apply([1.0, 0.0, 0.0]), forward, atol=1e-12)
    np.testing.assert_allclose(rotation.apply([0.0, 0.0, 1.0]), [0, 0, 1], atol=1e-12)  # level: up stays up


def test_heading_90_true_without_convergence_is_yaw_0():
    rpy = geodetic.map_rpy_deg_from_ned(0.0, 0.0, math.radians(90.0), 0.0)
    np.testing.assert_allclose(rpy, [0.0, 0.0, 0.0], atol=1e-12)


def test_sbet_pitch_nose_up_and_roll_right_side_down():
    pitched = geodetic.map_rotation_from_ned(0.0, math.radians(10.0), math.radians(90.0), 0.0)
    np.testing.assert_allclose(pitched.apply([1, 0, 0]), [math.cos(math.radians(10)), 0, math.sin(math.radians(10))])
    rolled = geodetic.map_rotation_from_ned(math.radians(10.0), 0.0, math.radians(90.0), 0.0)
    right = rolled.apply([0.0, -1.0, 0.0])  # the project's body y points left
    assert right[2] == pytest.approx(-math.sin(math.radians(10.0)))  # the right side goes down


def test_attitude_equals_the_explicit_frame_change_for_any_angles():
    """R_map_body = Rz(γ)·A·R_ned_body·B with A (NED → ENU) and B (FLU → FRD) written out as matrices."""
    a_ned_to_enu = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    b_flu_to_frd = np.diag([1.0, -1.0, -1.0])
    rng = np.random.default_rng(3)
    for _ in range(50):
        roll, pitch = rng.uniform(-math.pi, math.pi), rng.uniform(-1.5, 1.5)
        heading, gamma_deg = rng.uniform(0.0, 2 * math.pi), rng.uniform(-5.0, 5.0)
        r_ned_body = _rz(heading) @ _ry(pitch) @ _rx(roll)
        expected = _rz(math.radians(gamma_deg)) @ a_ned_to_enu @ r_ned_body @ b_flu_to_frd
        got = geodetic.map_rotation_from_ned(roll, pitch, heading, gamma_deg).as_matrix()
        np.testing.assert_allclose(got, expected, atol=1e-12)
        back = geodetic.ned_from_map_rotation(Rotation.from_matrix(got), gamma_deg)
        np.testing.assert_allclose([b[0] for b in back], [roll, pitch, heading], atol=1e-10)


# --- meridian convergence -----------------------------------------------------------------------------------
def test_meridian_convergence_in_tm35fin_matches_the_hand_computation():
    lon, lat = geodetic.geodetic_from_map([X0], [Y0], geodetic.projected_crs(CRS))
    assert lon[0] == pytest.approx(LON0_DEG, abs=1e-6) and lat[0] == pytest.approx(LAT0_DEG, abs=1e-6)
    # The series by hand, GRS 80: γ = Δλ·sin φ·(1 + Δλ²cos²φ(1 + 3η² + 2η⁴)/3).
    dl, phi = math.radians(lon[0] - 27.0), math.radians(lat[0])
    f = 1 / 298.257222101
    eta2 = f * (2 - f) / (1 - f) ** 2 * math.cos(phi) ** 2
    series_deg = math.degrees(dl * math.sin(phi) * (1 + dl**2 * math.cos(phi) ** 2 * (1 + 3 * eta2 + 2 * eta2**2) / 3))
    gamma = geodetic.meridian_convergence_deg(lon, lat, geodetic.projected_crs(CRS))[0]
    assert series_deg == pytest.approx(GAMMA0_DEG, abs=1e-6)
    assert gamma == pytest.approx(GAMMA0_DEG, abs=1e-6)  # west of 27°E: negative, −1.88° (not −1.2°)
    # And its meaning: the meridian through the point runs on the map at grid azimuth −γ (true north lies
    # east of grid north here).
    to_map = Transformer.from_crs("EPSG:4258", CRS, always_xy=True)
    xa, ya = to_map.transform(lon[0], lat[0])
    xb, yb = to_map.transform(lon[0], lat[0] + 1e-4)
    assert math.degrees(math.atan2(xb - xa, yb - ya)) == pytest.approx(-gamma, abs=1e-5)


def test_convergence_is_zero_on_the_central_meridian_and_positive_east_of_it():
    crs = geodetic.projected_crs(CRS)
    gamma = geodetic.meridian_convergence_deg([27.0, 29.0], [LAT0_DEG, LAT0_DEG], crs)
    assert gamma[0] == pytest.approx(0.0, abs=1e-12)
    assert gamma[1] == pytest.approx(2.0 * math.sin(math.radians(LAT0_DEG)), rel=1e-3)


def test_heading_true_north_becomes_grid_yaw_turned_by_the_convergence():
    """Fails if the convergence were left out: yaw would be 90°, the forward axis along grid north."""
    trajectory = sbet_to_trajectory(_sbet(heading_rad=0.0), None, CRS)
    yaw = trajectory.rpy_deg[:, 2]
    np.testing.assert_allclose(yaw, 90.0 + GAMMA0_DEG, atol=1e-5)  # 88.1224°
    assert np.all(np.abs(yaw - 90.0) > 1.8)
    # The forward axis runs along the meridian on the map: grid azimuth +1.8776°.
    forward = trajectory.rotations.apply([1.0, 0.0, 0.0])
    np.testing.assert_allclose(np.degrees(np.arctan2(forward[:, 0], forward[:, 1])), -GAMMA0_DEG, atol=1e-5)


def test_position_is_the_projected_one():
    trajectory = sbet_to_trajectory(_sbet(), None, CRS, origin_m=[X0, Y0, 0.0])
    world = trajectory.xyz_m + trajectory.origin_m
    np.testing.assert_allclose(world[:, :2], [[X0, Y0]] * 5, atol=0.05)  # LON0/LAT0 are rounded to 1e-6°
    np.testing.assert_allclose(world[:, 2], 150.0)  # no geoid: ellipsoidal height


# --- round trip ----------------------------------------------------------------------------------------------
def test_trajectory_to_sbet_file_and_back_within_a_millimetre_and_a_microdegree(tmp_path):
    trajectory = _synthetic_trajectory()
    records = trajectory_to_sbet(trajectory, CRS, geoid_offset_m=17.25, time_offset_s=-12.5)
    accuracy = trajectory_to_smrmsg(trajectory, CRS, rate_hz=None, time_offset_s=-12.5)
    write_sbet(tmp_path / "sbet.out", records)
    write_smrmsg(tmp_path / "smrmsg.out", accuracy)
    back = read_sbet_trajectory(
        tmp_path / "sbet.out",
        CRS,
        smrmsg_path=tmp_path / "smrmsg.out",
        origin_m=trajectory.origin_m,
        geoid_offset_m=17.25,
        time_offset_s=-12.5,
    )
    np.testing.assert_allclose(back.time_s, trajectory.time_s, rtol=0, atol=1e-9)
    assert np.max(np.abs(back.xyz_m - trajectory.xyz_m)) < 1e-3
    assert np.max(_angle_between_deg(back.rotations, trajectory.rotations)) < 1e-6
    assert np.max(np.abs(back.sigma_xyz_m - trajectory.sigma_xyz_m)) < 1e-6
    assert np.max(np.abs(back.sigma_rpy_deg - trajectory.sigma_rpy_deg)) < 1e-9
    # The height written is ellipsoidal: map z + N.
    np.testing.assert_allclose(records.height_m, trajectory.xyz_m[:, 2] + trajectory.origin_m[2] + 17.25)
    np.testing.assert_allclose(records.time_s, trajectory.time_s + 12.5)
    assert np.all((records.heading_rad >= 0) & (records.heading_rad < 2 * math.pi))


def test_sbet_to_trajectory_and_back_keeps_the_template_fields():
    records = trajectory_to_sbet(_synthetic_trajectory(n=400), CRS)
    n = len(records)
    extra = {name: np.linspace(0.1, 0.2, n) * (k + 1) for k, name in enumerate(SBET_FIELDS[10:])}
    template = SbetRecords(**{name: getattr(records, name) for name in SBET_FIELDS[:10]}, **extra, source="orig.out")
    trajectory = sbet_to_trajectory(template, None, CRS)
    again = trajectory_to_sbet(trajectory, CRS, template=template)
    for name in SBET_FIELDS[10:]:
        np.testing.assert_array_equal(getattr(again, name), getattr(template, name), err_msg=name)
    np.testing.assert_array_equal(again.time_s, template.time_s)
    np.testing.assert_allclose(again.latitude_rad, template.latitude_rad, rtol=0, atol=1e-12)  # 6 µm
    np.testing.assert_allclose(again.height_m, template.height_m, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="template must have the trajectory's times"):
        trajectory_to_sbet(trajectory.thinned(20.0), CRS, template=template)


def test_time_offset_moves_the_trajectory_times():
    trajectory = sbet_to_trajectory(_sbet(), None, CRS, time_offset_s=100.0)
    np.testing.assert_allclose(trajectory.time_s, 345_700.0 + 0.005 * np.arange(5))


# --- velocities ----------------------------------------------------------------------------------------------
def test_velocities_are_true_north_east_down_of_the_map_motion():
    """Driving grid north at 1 m/s and climbing 0.5 m/s at (X0, Y0): true azimuth of the motion = grid
    azimuth + γ = −1.8776°, true speed 1/k."""
    n = 201
    t = 345_600.0 + 0.005 * np.arange(n)
    xyz = np.column_stack([np.zeros(n), t - t[0], 0.5 * (t - t[0])])
    trajectory = Trajectory.from_rpy(t, xyz, np.zeros((n, 3)), origin_m=[X0, Y0, 100.0])
    records = trajectory_to_sbet(trajectory, CRS)
    k = geodetic.grid_factors([LON0_DEG], [LAT0_DEG], geodetic.projected_crs(CRS))[1][0]
    assert 0.9996 < k < 1.0001
    gamma = math.radians(GAMMA0_DEG)
    np.testing.assert_allclose(records.velocity_x_mps, math.cos(gamma) / k, atol=1e-6)  # north (wander 0)
    np.testing.assert_allclose(records.velocity_y_mps, math.sin(gamma) / k, atol=1e-6)  # east: a little west
    np.testing.assert_allclose(records.velocity_z_mps, -0.5, atol=1e-9)  # down
    # In a wander frame turned by α = 30°: north = vx·cos α − vy·sin α, east = vx·sin α + vy·cos α.
    alpha = math.radians(30.0)
    template = SbetRecords(**{**{f: getattr(records, f) for f in SBET_FIELDS}, "wander_angle_rad": np.full(n, alpha)})
    turned = trajectory_to_sbet(trajectory, CRS, template=template)
    north = turned.velocity_x_mps * math.cos(alpha) - turned.velocity_y_mps * math.sin(alpha)
    east = turned.velocity_x_mps * math.sin(alpha) + turned.velocity_y_mps * math.cos(alpha)
    np.testing.assert_allclose(north, records.velocity_x_mps, atol=1e-12)
    np.testing.assert_allclose(east, records.velocity_y_mps, atol=1e-12)


# --- heights ----------------------------------------------------------------------------------------------------
def _write_gtx(path, value_at_node: float, elsewhere: float) -> None:
    """A 5 × 5 GTX geoid grid (big-endian header: south-west latitude, longitude, steps in degrees, rows,
    columns; then float32 rows from south to north), 59–63°N, 20–28°E, ``value_at_node`` at 61°N 24°E."""
    values = np.full((5, 5), elsewhere, dtype=">f4")
    values[2, 2] = value_at_node
    path.write_bytes(struct.pack(">4d2i", 59.0, 20.0, 1.0, 2.0, 5, 5) + values.tobytes())


def test_height_is_ellipsoidal_minus_the_geoid(tmp_path):
    constant = sbet_to_trajectory(_sbet(), None, CRS, origin_m=[X0, Y0, 0.0], geoid_offset_m=18.5)
    np.testing.assert_allclose(constant.xyz_m[:, 2], 150.0 - 18.5)
    grid = tmp_path / "geoid.gtx"
    _write_gtx(grid, 18.0, 17.5)
    np.testing.assert_allclose(geodetic.geoid_undulation_m([24.0, 25.0], [61.0, 61.0], grid), [18.0, 17.75])
    gridded = sbet_to_trajectory(_sbet(lat_deg=61.0, lon_deg=24.0), None, CRS, origin_m=[0, 0, 0], geoid_grid=grid)
    np.testing.assert_allclose(gridded.xyz_m[:, 2], 150.0 - 18.0, atol=1e-6)
    records = trajectory_to_sbet(gridded, CRS, geoid_grid=grid)
    np.testing.assert_allclose(records.height_m, 150.0, atol=1e-6)


def test_geoid_refusals(tmp_path):
    grid = tmp_path / "geoid.gtx"
    _write_gtx(grid, 18.0, 17.5)
    with pytest.raises(InputFormatError, match=r"does not cover 5 of 5 positions, the first at 65\.000000°N"):
        sbet_to_trajectory(_sbet(lat_deg=65.0, lon_deg=24.0), None, CRS, geoid_grid=grid)
    with pytest.raises(InputFormatError, match="cannot open the geoid grid"):
        sbet_to_trajectory(_sbet(), None, CRS, geoid_grid=tmp_path / "missing.gtx")
    with pytest.raises(ConfigError, match="not both"):
        sbet_to_trajectory(_sbet(), None, CRS, geoid_grid=grid, geoid_offset_m=18.0)


# --- smrmsg --------------------------------------------------------------------------------------------------
def test_smrmsg_is_interpolated_onto_the_sbet_times():
    t_smrmsg = 345_600.0 + np.arange(0.0, 4.0)  # 1 Hz
    accuracy = _smrmsg(t_smrmsg, north_rms_m=0.01 + 0.01 * np.arange(4.0), heading_rms_arcmin=[3.0, 6.0, 6.0, 6.0])
    t = 345_600.0 + np.array([0.0, 0.25, 0.5, 2.999, 3.0, 3.2])
    at = interpolate_smrmsg(accuracy, t)
    np.testing.assert_array_equal(at.time_s, t)
    np.testing.assert_allclose(at.north_rms_m, [0.01, 0.0125, 0.015, 0.03999, 0.04, 0.04])  # held past the end
    np.testing.assert_allclose(at.heading_rms_arcmin, [3.0, 3.75, 4.5, 6.0, 6.0, 6.0])


def test_smrmsg_sigmas_in_the_map_frame():
    """σx, σy: the north, east RMS turned by γ = −1.8776° and scaled by k; σ attitude arc-minutes / 60."""
    n = 400
    records = _sbet(n, heading_rad=0.3)
    accuracy = _smrmsg(
        345_600.0 + np.arange(3.0),
        north_rms_m=0.03,
        east_rms_m=0.01,
        down_rms_m=0.05,
        roll_rms_arcmin=0.6,
        pitch_rms_arcmin=0.9,
        heading_rms_arcmin=3.0,
    )
    trajectory = sbet_to_trajectory(records, accuracy, CRS)
    k = geodetic.grid_factors([LON0_DEG], [LAT0_DEG], geodetic.projected_crs(CRS))[1][0]
    c2, s2 = math.cos(math.radians(GAMMA0_DEG)) ** 2, math.sin(math.radians(GAMMA0_DEG)) ** 2
    sx = k * math.sqrt(c2 * 0.01**2 + s2 * 0.03**2)  # 0.0100406 · k: x is almost east
    sy = k * math.sqrt(s2 * 0.01**2 + c2 * 0.03**2)
    np.testing.assert_allclose(trajectory.sigma_xyz_m, [[sx, sy, 0.05]] * n, rtol=1e-7)
    assert trajectory.sigma_xyz_m[0, 0] == pytest.approx(0.01004, abs=2e-5)
    np.testing.assert_allclose(trajectory.sigma_rpy_deg, [[0.01, 0.015, 0.05]] * n, rtol=1e-12)


def test_smrmsg_that_does_not_overlap_the_sbet_is_refused(tmp_path):
    accuracy = _smrmsg(1000.0 + np.arange(5.0))
    write_smrmsg(tmp_path / "smrmsg_other.out", accuracy)
    write_sbet(tmp_path / "sbet.out", _sbet())
    with pytest.raises(InputFormatError) as caught:
        read_sbet_trajectory(tmp_path / "sbet.out", CRS, smrmsg_path=tmp_path / "smrmsg_other.out")
    message = str(caught.value)
    assert "smrmsg_other.out spans 1000.000–1004.000 s" in message
    assert "sbet.out 345600.000–345600.020 s" in message and "do not overlap" in message


# --- refusals ------------------------------------------------------------------------------------------------
def _raw(path, values) -> None:
    np.asarray(values, dtype="<f8").tofile(path)


def _valid_table(n: int = 4) -> np.ndarray:
    return _sbet(n).as_array()


def test_sbet_size_not_a_multiple_of_136_is_refused(tmp_path):
    path = tmp_path / "sbet.out"
    path.write_bytes(_valid_table(3).tobytes() + b"\0" * 10)
    with pytest.raises(InputFormatError, match=r"sbet\.out has 418 bytes, not a multiple of its 136-byte record"):
        read_sbet(path)


def test_smrmsg_given_as_sbet_is_named(tmp_path):
    path = tmp_path / "smrmsg.out"
    write_smrmsg(path, _smrmsg(345_600.0 + np.arange(3.0)))  # 240 bytes: 80 · 3, not 136 · k
    with pytest.raises(InputFormatError, match="is it an smrmsg file"):
        read_sbet(path)


def test_empty_and_missing_files_are_refused(tmp_path):
    (tmp_path / "empty.out").write_bytes(b"")
    with pytest.raises(InputFormatError, match=r"SBET file .*empty\.out is empty \(0 bytes\)"):
        read_sbet(tmp_path / "empty.out")
    with pytest.raises(InputFormatError, match=r"smrmsg file .*empty\.out is empty"):
        read_smrmsg(tmp_path / "empty.out")
    with pytest.raises(InputFormatError, match=r"SBET file .*nope\.out not found"):
        read_sbet(tmp_path / "nope.out")


def test_non_finite_values_are_refused(tmp_path):
    table = _valid_table()
    table[2, SBET_FIELDS.index("height_m")] = np.nan
    _raw(tmp_path / "sbet.out", table)
    with pytest.raises(InputFormatError, match=r"sbet\.out: record 3 of 4 \(byte 272\) has height_m = nan"):
        read_sbet(tmp_path / "sbet.out")


@pytest.mark.parametrize("step, how", [(0.0, "repeats the time of"), (-0.002, "goes back in time from")])
def test_times_that_do_not_increase_are_refused(tmp_path, step, how):
    table = _valid_table()
    table[2, 0] = table[1, 0] + step
    _raw(tmp_path / "sbet.out", table)
    with pytest.raises(InputFormatError, match=rf"times must increase strictly, but record 3 of 4 .* {how} record 2"):
        read_sbet(tmp_path / "sbet.out")


@pytest.mark.parametrize(
    "name, value, limit",
    [("latitude_rad", 61.2, "π/2"), ("longitude_rad", 24.9, "2π"), ("heading_rad", 270.0, "2π")],
)
def test_angles_in_degrees_are_refused(tmp_path, name, value, limit):
    table = _valid_table()
    table[:, SBET_FIELDS.index(name)] = value
    _raw(tmp_path / "sbet.out", table)
    with pytest.raises(InputFormatError, match=rf"{name} = {value:g}, beyond ±{limit}: .*look like degrees"):
        read_sbet(tmp_path / "sbet.out")


def test_smrmsg_refusals(tmp_path):
    path = tmp_path / "smrmsg.out"
    good = _smrmsg(345_600.0 + np.arange(4.0)).as_array()
    radians = good.copy()
    radians[:, 7:] = np.radians(radians[:, 7:] / 60.0)  # 1.5′ = 0.00044 rad
    _raw(path, radians)
    with pytest.raises(InputFormatError, match=r"attitude RMS are tiny .* look like radians"):
        read_smrmsg(path)
    negative = good.copy()
    negative[1, 2] = -0.01
    _raw(path, negative)
    with pytest.raises(InputFormatError, match="record 2 of 4 .* east_rms_m = -0.01, but an RMS cannot be negative"):
        read_smrmsg(path)
    path.write_bytes(good.tobytes()[:-8])
    with pytest.raises(InputFormatError, match="312 bytes, not a multiple of its 80-byte record"):
        read_smrmsg(path)
    infinite = good.copy()
    infinite[0, 9] = np.inf
    _raw(path, infinite)
    with pytest.raises(InputFormatError, match="heading_rms_arcmin = inf"):
        read_smrmsg(path)


def test_writing_what_the_reader_would_refuse_is_refused_and_leaves_no_file(tmp_path):
    records = _sbet(latitude_rad=61.2)  # degrees
    with pytest.raises(OutputError, match=r"refusing to write SBET .*look like degrees"):
        write_sbet(tmp_path / "sbet.out", records)
    assert list(tmp_path.iterdir()) == []


def test_crs_refusals():
    with pytest.raises(ConfigError, match="not projected"):
        sbet_to_trajectory(_sbet(), None, "EPSG:4258")
    with pytest.raises(ConfigError, match="cannot read the coordinate reference system"):
        sbet_to_trajectory(_sbet(), None, "EPSG:999999")
