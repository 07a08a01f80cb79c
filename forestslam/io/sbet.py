"""Applanix SBET trajectories and their smrmsg accuracy files, and their conversion to and from a Trajectory.

SBET ("smoothed best estimate of trajectory", POSPac's ``sbet_*.out``): no header, records of 17 little-endian
float64 (136 bytes) in the order of :data:`SBET_FIELDS`: time [s], latitude, longitude [rad], ellipsoidal height
[m], x, y, z velocity [m/s], roll, pitch, platform (true) heading, wander angle [rad], x, y, z body acceleration
[m/s²], x, y, z body angular rate [rad/s].

smrmsg (``smrmsg_*.out``): the same layout with 10 float64 (80 bytes) per record, :data:`SMRMSG_FIELDS`: time [s],
north, east, down position RMS [m], north, east, down velocity RMS [m/s], roll, pitch, heading RMS in
arc-minutes, as POSPac exports them. Arc-minutes are checked by size: the largest of the three columns'
medians must reach :data:`MIN_ATTITUDE_RMS_ARCMIN` (0.01′ = 0.6″, far better than any INS; the best
post-processed roll and pitch are about 0.15′). Radians would be some 3 400 times smaller (0.05° is 0.0009 rad)
and are refused. Degrees (60 times smaller than arc-minutes) cannot be told from a very good solution and are
not detected. An smrmsg usually has fewer records than its SBET (1 Hz against 200 Hz): it is interpolated
onto the SBET's times.

Velocities are in the wander frame: a north-east-down frame turned about down by the wander angle α, its x
axis at azimuth α (clockwise from true north): north = vx·cos α − vy·sin α, east = vx·sin α + vy·cos α,
down = vz. With α = 0 (what :func:`trajectory_to_sbet` writes without a template) x is north, y east, z down.
The sign of α is this module's reading of the wander-azimuth frame, not checked against a POSPac export;
positions and attitude do not depend on it, and the trajectory does not use velocities (they are written so
other software finds plausible values).

The conversion to the project's map frame (positions, heights, meridian convergence, attitude) is in
:mod:`forestslam.io.geodetic`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import ConfigError, InputFormatError, OutputError
from ..geometry.pose import Trajectory
from . import geodetic
from .atomic import atomic_output
from .trajectory import local_origin

Array = NDArray[np.float64]

SBET_FIELDS = (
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
SMRMSG_FIELDS = (
    "time_s",
    "north_rms_m",
    "east_rms_m",
    "down_rms_m",
    "north_velocity_rms_mps",
    "east_velocity_rms_mps",
    "down_velocity_rms_mps",
    "roll_rms_arcmin",
    "pitch_rms_arcmin",
    "heading_rms_arcmin",
)
SBET_RECORD_BYTES = 8 * len(SBET_FIELDS)  # 136
SMRMSG_RECORD_BYTES = 8 * len(SMRMSG_FIELDS)  # 80
MIN_ATTITUDE_RMS_ARCMIN = 0.01
ARCMIN_PER_DEG = 60.0
TIME_MATCH_S = 1e-6  # a trajectory's times within this of a template's are the template's times

_DTYPE = np.dtype("<f8")
_ANGLE_FIELDS = ("roll_rad", "pitch_rad", "heading_rad", "wander_angle_rad")
_ATTITUDE_RMS_FIELDS = ("roll_rms_arcmin", "pitch_rms_arcmin", "heading_rms_arcmin")


# --- records -------------------------------------------------------------------------------------------
def _freeze_columns(records: Any, names: tuple[str, ...]) -> None:
    """Copy each named field to a read-only (n,) float64 array, all of one length."""
    n = None
    for name in names:
        column = np.array(getattr(records, name), dtype=np.float64, order="C")
        if column.ndim != 1 or (n is not None and column.shape[0] != n):
            raise ValueError(f"{type(records).__name__}.{name} must be 1-D of length {n}, got shape {column.shape}")
        n = column.shape[0]
        column.setflags(write=False)
        object.__setattr__(records, name, column)


@dataclass(frozen=True, eq=False)
class SbetRecords:
    """The records of an SBET, one (n,) array per field, in the file's units (see the module docstring).

    ``source`` names the file the records came from, for messages ("" when built in memory).
    """

    time_s: Array
    latitude_rad: Array
    longitude_rad: Array
    height_m: Array  # ellipsoidal
    velocity_x_mps: Array  # wander frame
    velocity_y_mps: Array
    velocity_z_mps: Array
    roll_rad: Array
    pitch_rad: Array
    heading_rad: Array  # platform heading from true north
    wander_angle_rad: Array
    acceleration_x_mps2: Array  # body frame
    acceleration_y_mps2: Array
    acceleration_z_mps2: Array
    angular_rate_x_radps: Array  # body frame
    angular_rate_y_radps: Array
    angular_rate_z_radps: Array
    source: str = field(default="", compare=False, kw_only=True)

    def __post_init__(self) -> None:
        _freeze_columns(self, SBET_FIELDS)

    @classmethod
    def from_array(cls, values: ArrayLike, *, source: str = "") -> "SbetRecords":
        """From an (n, 17) array whose columns are :data:`SBET_FIELDS`."""
        values = np.asarray(values, dtype=np.float64)
        if values.ndim != 2 or values.shape[1] != len(SBET_FIELDS):
            raise ValueError(f"SBET records need an (n, {len(SBET_FIELDS)}) array, got shape {values.shape}")
        return cls(*values.T, source=source)

    def as_array(self) -> Array:
        """(n, 17) float64, columns :data:`SBET_FIELDS`: the file's layout."""
        return np.column_stack([getattr(self, name) for name in SBET_FIELDS])

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def span_s(self) -> tuple[float, float]:
        return float(self.time_s[0]), float(self.time_s[-1])


@dataclass(frozen=True, eq=False)
class SmrmsgRecords:
    """The records of an smrmsg accuracy file, one (n,) array per field: RMS in metres, metres per second and
    arc-minutes (see the module docstring). ``source`` names the file, for messages."""

    time_s: Array
    north_rms_m: Array
    east_rms_m: Array
    down_rms_m: Array
    north_velocity_rms_mps: Array
    east_velocity_rms_mps: Array
    down_velocity_rms_mps: Array
    roll_rms_arcmin: Array
    pitch_rms_arcmin: Array
    heading_rms_arcmin: Array
    source: str = field(default="", compare=False, kw_only=True)

    def __post_init__(self) -> None:
        _freeze_columns(self, SMRMSG_FIELDS)

    @classmethod
    def from_array(cls, values: ArrayLike, *, source: str = "") -> "SmrmsgRecords":
        """From an (n, 10) array whose columns are :data:`SMRMSG_FIELDS`."""
        values = np.asarray(values, dtype=np.float64)
        if values.ndim != 2 or values.shape[1] != len(SMRMSG_FIELDS):
            raise ValueError(f"smrmsg records need an (n, {len(SMRMSG_FIELDS)}) array, got shape {values.shape}")
        return cls(*values.T, source=source)

    def as_array(self) -> Array:
        """(n, 10) float64, columns :data:`SMRMSG_FIELDS`: the file's layout."""
        return np.column_stack([getattr(self, name) for name in SMRMSG_FIELDS])

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def span_s(self) -> tuple[float, float]:
        return float(self.time_s[0]), float(self.time_s[-1])


# --- checks shared by reading and writing ----------------------------------------------------------------
def _record(i: int, n: int, record_bytes: int) -> str:
    return f"record {i + 1:,} of {n:,} (byte {i * record_bytes:,})"


def _common_problem(values: Array, names: tuple[str, ...]) -> str | None:
    """The first of: no records, a value not finite, times not increasing strictly; None when all is well."""
    n, record_bytes = values.shape[0], 8 * len(names)
    if n == 0:
        return "it has no records"
    bad_rows = np.flatnonzero(~np.all(np.isfinite(values), axis=1))
    if bad_rows.size:
        i = int(bad_rows[0])
        j = int(np.flatnonzero(~np.isfinite(values[i]))[0])
        return (
            f"{_record(i, n, record_bytes)} has {names[j]} = {values[i, j]} (not a finite number); "
            f"{bad_rows.size:,} records have such values"
        )
    t = values[:, 0]
    steps = np.diff(t)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        i = int(bad[0])
        how = "repeats the time of" if steps[i] == 0 else "goes back in time from"
        return (
            f"times must increase strictly, but {_record(i + 1, n, record_bytes)} at {t[i + 1]:.6f} s {how} "
            f"record {i + 1:,} at {t[i]:.6f} s ({bad.size:,} such steps)"
        )
    return None


def _sbet_problem(values: Array) -> str | None:
    problem = _common_problem(values, SBET_FIELDS)
    if problem:
        return problem
    n = values.shape[0]
    # Angles are radians; degrees show by range (latitude 61° is beyond π/2). Near the equator and Greenwich
    # degrees stay within the radian ranges and cannot be told apart.
    for name, limit, limit_name in (
        ("latitude_rad", math.pi / 2, "±π/2"),
        ("longitude_rad", 2 * math.pi, "±2π"),
        *((name, 2 * math.pi, "±2π") for name in _ANGLE_FIELDS),
    ):
        column = values[:, SBET_FIELDS.index(name)]
        beyond = np.flatnonzero(np.abs(column) > limit + 1e-9)
        if beyond.size:
            i = int(beyond[0])
            return (
                f"{_record(i, n, SBET_RECORD_BYTES)} has {name} = {column[i]:.6g}, beyond {limit_name}: SBET "
                f"angles are radians and these look like degrees ({beyond.size:,} records); convert them to radians"
            )
    return None


def _smrmsg_problem(values: Array) -> str | None:
    problem = _common_problem(values, SMRMSG_FIELDS)
    if problem:
        return problem
    n = values.shape[0]
    negative = np.flatnonzero(np.any(values[:, 1:] < 0, axis=1))
    if negative.size:
        i = int(negative[0])
        j = 1 + int(np.flatnonzero(values[i, 1:] < 0)[0])
        where = _record(i, n, SMRMSG_RECORD_BYTES)
        return f"{where} has {SMRMSG_FIELDS[j]} = {values[i, j]:g}, but an RMS cannot be negative"
    columns = [SMRMSG_FIELDS.index(name) for name in _ATTITUDE_RMS_FIELDS]
    largest_median = float(np.max(np.median(values[:, columns], axis=0)))
    if largest_median < MIN_ATTITUDE_RMS_ARCMIN:
        return (
            f"its attitude RMS are tiny (the largest median of roll, pitch, heading RMS is {largest_median:.3g}, "
            f"below {MIN_ATTITUDE_RMS_ARCMIN:g} arc-minute, better than any INS): smrmsg attitude RMS are "
            f"arc-minutes and these look like radians (or are zero); convert them to arc-minutes"
        )
    return None


# --- reading and writing -----------------------------------------------------------------------------------
def _read_float64_records(path: Path, n_fields: int, what: str, other: tuple[str, int]) -> Array:
    """The file's values as (n, n_fields) float64, or InputFormatError naming the file and the problem."""
    record_bytes = 8 * n_fields
    try:
        if path.is_dir():
            raise InputFormatError(f"{what} file {path} is a folder, not a file")
        size = path.stat().st_size
    except FileNotFoundError:
        raise InputFormatError(f"{what} file {path} not found") from None
    except OSError as exc:
        raise InputFormatError(f"cannot read {what} file {path}: {exc.strerror or exc}") from None
    if size == 0:
        raise InputFormatError(
            f"{what} file {path} is empty (0 bytes); it should hold {record_bytes}-byte records "
            f"({n_fields} float64) and no header"
        )
    if size % record_bytes:
        other_what, other_bytes = other
        hint = (
            f"; its size is a multiple of {other_bytes} bytes: is it an {other_what} file?"
            if size % other_bytes == 0
            else ""
        )
        raise InputFormatError(
            f"{what} file {path} has {size:,} bytes, not a multiple of its {record_bytes}-byte record "
            f"({n_fields} little-endian float64): {size // record_bytes:,} whole records and {size % record_bytes} "
            f"bytes left over; the file is truncated or not an {what}{hint}"
        )
    try:
        values = np.fromfile(path, dtype=_DTYPE)
    except OSError as exc:
        raise InputFormatError(f"cannot read {what} file {path}: {exc.strerror or exc}") from None
    return values.astype(np.float64).reshape(-1, n_fields)


def read_sbet(path: str | Path) -> SbetRecords:
    """Read an SBET file and check it.

    Raises
    ------
    InputFormatError
        Missing or empty file, a size not a multiple of 136 bytes, values not finite, times not increasing
        strictly, latitude, longitude or attitude in degrees (by range: |latitude| > π/2, |longitude| or an
        attitude angle > 2π). The message names the file, the record and the problem.
    """
    path = Path(path)
    values = _read_float64_records(path, len(SBET_FIELDS), "SBET", ("smrmsg", SMRMSG_RECORD_BYTES))
    problem = _sbet_problem(values)
    if problem:
        raise InputFormatError(f"SBET file {path}: {problem}")
    return SbetRecords.from_array(values, source=str(path))


def read_smrmsg(path: str | Path) -> SmrmsgRecords:
    """Read an smrmsg accuracy file and check it.

    Raises
    ------
    InputFormatError
        Missing or empty file, a size not a multiple of 80 bytes, values not finite, times not increasing
        strictly, a negative RMS, attitude RMS in radians (by size, see the module docstring).
    """
    path = Path(path)
    values = _read_float64_records(path, len(SMRMSG_FIELDS), "smrmsg", ("SBET", SBET_RECORD_BYTES))
    problem = _smrmsg_problem(values)
    if problem:
        raise InputFormatError(f"smrmsg file {path}: {problem}")
    return SmrmsgRecords.from_array(values, source=str(path))


def _write_float64_records(path: Path, values: Array, protect: tuple[str | Path, ...]) -> Path:
    with atomic_output(path, protect=protect) as tmp:
        np.ascontiguousarray(values, dtype=_DTYPE).tofile(tmp)  # little-endian whatever the machine
    return path


def write_sbet(path: str | Path, records: SbetRecords, *, protect: tuple[str | Path, ...] = ()) -> Path:
    """Write ``records`` as an SBET file, atomically; refuses (OutputError) records :func:`read_sbet` would refuse."""
    path = Path(path)
    values = records.as_array()
    problem = _sbet_problem(values)
    if problem:
        raise OutputError(f"refusing to write SBET {path}: {problem}")
    return _write_float64_records(path, values, protect)


def write_smrmsg(path: str | Path, records: SmrmsgRecords, *, protect: tuple[str | Path, ...] = ()) -> Path:
    """Write ``records`` as an smrmsg file, atomically; refuses (OutputError) what :func:`read_smrmsg` would."""
    path = Path(path)
    values = records.as_array()
    problem = _smrmsg_problem(values)
    if problem:
        raise OutputError(f"refusing to write smrmsg {path}: {problem}")
    return _write_float64_records(path, values, protect)


# --- smrmsg onto the SBET's times ------------------------------------------------------------------------------
def interpolate_smrmsg(smrmsg: SmrmsgRecords, time_s: ArrayLike, *, target: str = "the SBET") -> SmrmsgRecords:
    """The accuracies at ``time_s`` (n,) seconds, linear between records.

    Times before the first record or after the last take that record's values (an SBET often runs a fraction
    of a second beyond its 1 Hz smrmsg). Raises :class:`InputFormatError` with both spans when the smrmsg's
    times do not overlap ``time_s`` at all (another run, another time base); ``target`` names the other file.
    """
    t = np.asarray(time_s, dtype=np.float64)
    first, last = smrmsg.span_s
    if t.size == 0 or last < t[0] or first > t[-1]:
        asked = f"{t[0]:.3f}–{t[-1]:.3f} s" if t.size else "no time"
        name = f"smrmsg {smrmsg.source}" if smrmsg.source else "the smrmsg"
        raise InputFormatError(
            f"{name} spans {first:.3f}–{last:.3f} s and {target} {asked}: they do not overlap; give the accuracy "
            f"file of this SBET (the same run, the same time base)"
        )
    values = smrmsg.as_array()
    columns = [t] + [np.interp(t, smrmsg.time_s, values[:, k]) for k in range(1, values.shape[1])]
    return SmrmsgRecords(*columns, source=smrmsg.source)


# --- SBET ↔ Trajectory -------------------------------------------------------------------------------------
def _undulation_m(
    longitude_deg: Array, latitude_deg: Array, geoid_offset_m: float, geoid_grid: str | Path | None
) -> Array | float:
    """N, the height of the geoid above the ellipsoid: from the grid when given, else the constant offset."""
    if not math.isfinite(geoid_offset_m):
        raise ConfigError(f"the geoid offset {geoid_offset_m} m is not a finite number")
    if geoid_grid is None:
        return float(geoid_offset_m)
    if geoid_offset_m != 0.0:
        raise ConfigError(
            f"give either a constant geoid offset ({geoid_offset_m} m) or a geoid grid ({geoid_grid}), not both"
        )
    return geodetic.geoid_undulation_m(longitude_deg, latitude_deg, geoid_grid)


def _check_time_offset(time_offset_s: float) -> None:
    if not math.isfinite(time_offset_s):
        raise ConfigError(f"the time offset {time_offset_s} s is not a finite number")


def sbet_to_trajectory(
    records: SbetRecords,
    smrmsg: SmrmsgRecords | None,
    crs: Any,
    *,
    origin_m: ArrayLike | None = None,
    geoid_offset_m: float = 0.0,
    geoid_grid: str | Path | None = None,
    time_offset_s: float = 0.0,
    geographic_crs: Any = None,
) -> Trajectory:
    """The SBET as a trajectory in the projected ``crs``, with the smrmsg's accuracies as its 1-σ.

    Steps:

    1. positions: latitude, longitude (in ``geographic_crs``, by default the geographic base of ``crs``) to
       easting, northing with pyproj; z = ellipsoidal height − N, N = ``geoid_offset_m`` or interpolated in
       ``geoid_grid`` (a grid PROJ reads), not both; N = 0 leaves z ellipsoidal;
    2. meridian convergence γ and scale k of ``crs`` at each position;
    3. attitude: R_map_body = Rz(90° − ψ + γ)·Ry(−θ)·Rx(φ) from roll φ, pitch θ, true heading ψ
       (:func:`forestslam.io.geodetic.map_rpy_deg_from_ned` has the derivation);
    4. with ``smrmsg``: its accuracies at the SBET's times; the north, east RMS turned into the map frame's x, y
       exactly for a diagonal covariance (σx² = k²(cos²γ·σe² + sin²γ·σn²), σy² = k²(sin²γ·σe² + cos²γ·σn²),
       the cross term dropped; at γ = 2° the turn changes a σ by 0.06 % of the difference of the two);
       σz = the down RMS; the roll, pitch, heading RMS from arc-minutes to degrees as σ roll, pitch, yaw;
    5. times + ``time_offset_s``; positions relative to ``origin_m`` (None: the first pose floored to 100 m,
       as :func:`forestslam.io.trajectory.read_trajectory` does).

    Raises :class:`InputFormatError` for positions the projection cannot take, a geoid grid that does not cover
    them, an smrmsg that does not overlap the SBET; :class:`ConfigError` for an unreadable or unprojected CRS.
    """
    _check_time_offset(time_offset_s)
    map_crs = geodetic.projected_crs(crs)
    lon = np.rad2deg(records.longitude_rad)
    lat = np.rad2deg(records.latitude_rad)
    x, y = geodetic.map_from_geodetic(lon, lat, map_crs, geographic_crs=geographic_crs)
    bad = np.flatnonzero(~(np.isfinite(x) & np.isfinite(y)))
    if bad.size:
        i = int(bad[0])
        raise InputFormatError(
            f"SBET {records.source or '(in memory)'}: {_record(i, len(records), SBET_RECORD_BYTES)} at "
            f"{lat[i]:.6f}°N {lon[i]:.6f}°E cannot be projected into {map_crs.name} ({bad.size:,} such records); "
            f"choose the CRS of the survey's area"
        )
    z = records.height_m - _undulation_m(lon, lat, geoid_offset_m, geoid_grid)
    convergence_deg, scale = geodetic.grid_factors(lon, lat, map_crs)
    rotation = geodetic.map_rotation_from_ned(records.roll_rad, records.pitch_rad, records.heading_rad, convergence_deg)
    sigmas: dict[str, Array] = {}
    if smrmsg is not None:
        target = f"the SBET {records.source}" if records.source else "the SBET"
        accuracy = interpolate_smrmsg(smrmsg, records.time_s, target=target)
        sigmas["sigma_xyz_m"] = _map_position_sigmas(accuracy, convergence_deg, scale)
        sigmas["sigma_rpy_deg"] = (
            np.column_stack([getattr(accuracy, name) for name in _ATTITUDE_RMS_FIELDS]) / ARCMIN_PER_DEG
        )
    world = np.column_stack([x, y, z])
    origin = local_origin(world[0], origin_m)
    return Trajectory(records.time_s + time_offset_s, world - origin, rotation.as_quat(), origin_m=origin, **sigmas)


def _map_position_sigmas(accuracy: SmrmsgRecords, convergence_deg: Array, scale: Array) -> Array:
    """(n, 3) σx, σy, σz: the north, east RMS turned by γ and scaled by k (step 4 of :func:`sbet_to_trajectory`)."""
    gamma = np.deg2rad(convergence_deg)
    c2, s2 = np.cos(gamma) ** 2, np.sin(gamma) ** 2
    var_e, var_n = accuracy.east_rms_m**2, accuracy.north_rms_m**2
    return np.column_stack(
        [scale * np.sqrt(c2 * var_e + s2 * var_n), scale * np.sqrt(s2 * var_e + c2 * var_n), accuracy.down_rms_m]
    )


def read_sbet_trajectory(
    sbet_path: str | Path,
    crs: Any,
    *,
    smrmsg_path: str | Path | None = None,
    origin_m: ArrayLike | None = None,
    geoid_offset_m: float = 0.0,
    geoid_grid: str | Path | None = None,
    time_offset_s: float = 0.0,
    geographic_crs: Any = None,
) -> Trajectory:
    """:func:`read_sbet` (and :func:`read_smrmsg`), then :func:`sbet_to_trajectory`: what a command line needs."""
    records = read_sbet(sbet_path)
    smrmsg = read_smrmsg(smrmsg_path) if smrmsg_path is not None else None
    return sbet_to_trajectory(
        records,
        smrmsg,
        crs,
        origin_m=origin_m,
        geoid_offset_m=geoid_offset_m,
        geoid_grid=geoid_grid,
        time_offset_s=time_offset_s,
        geographic_crs=geographic_crs,
    )


def _geodetic_of(
    trajectory: Trajectory, crs: Any, geographic_crs: Any
) -> tuple[Any, Array, Array, Array, Array, Array]:
    """The projected CRS, map positions (n, 3), longitude, latitude (n,) degrees, γ (n,) degrees and k (n,)."""
    map_crs = geodetic.projected_crs(crs)
    world = trajectory.xyz_m + trajectory.origin_m
    lon, lat = geodetic.geodetic_from_map(world[:, 0], world[:, 1], map_crs, geographic_crs=geographic_crs)
    bad = np.flatnonzero(~(np.isfinite(lon) & np.isfinite(lat)))
    if bad.size:
        i = int(bad[0])
        raise InputFormatError(
            f"trajectory pose {i:,} at x = {world[i, 0]:.3f}, y = {world[i, 1]:.3f} m lies outside "
            f"{map_crs.name}'s domain ({bad.size:,} such poses)"
        )
    convergence_deg, scale = geodetic.grid_factors(lon, lat, map_crs)
    return map_crs, world, lon, lat, convergence_deg, scale


def trajectory_to_sbet(
    trajectory: Trajectory,
    crs: Any,
    *,
    template: SbetRecords | None = None,
    geoid_offset_m: float = 0.0,
    geoid_grid: str | Path | None = None,
    time_offset_s: float = 0.0,
    geographic_crs: Any = None,
) -> SbetRecords:
    """SBET records of a trajectory in the projected ``crs``: the inverse of :func:`sbet_to_trajectory`.

    Steps:

    1. times − ``time_offset_s``; with a ``template`` (the SBET the trajectory came from) they must be the
       template's (within 1 µs) and the template's own are written;
    2. positions: map x, y (origin added back) to latitude, longitude; ellipsoidal height = z + N, N as in
       :func:`sbet_to_trajectory` (give the same ``geoid_offset_m`` or ``geoid_grid``);
    3. attitude: roll φ, pitch θ, true heading ψ (in [0, 2π)) of R_map_body with the convergence γ at each
       position, the inverse of step 3 there;
    4. velocities by finite differences (second order inside, first order at the ends) of the map positions and
       the height over time, turned from the map frame to true north, east (γ, k) and down, then into the wander
       frame of the template's wander angle (0 without a template);
    5. wander angle, body accelerations and angular rates: the template's, else 0 (not reconstructed).
    """
    _check_time_offset(time_offset_s)
    map_crs, world, lon, lat, convergence_deg, scale = _geodetic_of(trajectory, crs, geographic_crs)
    n = len(trajectory)
    time_s = trajectory.time_s - time_offset_s
    if template is not None:
        if len(template) != n or np.max(np.abs(template.time_s - time_s)) > TIME_MATCH_S:
            raise ValueError(
                f"the template SBET {template.source} has {len(template):,} records over "
                f"{template.span_s[0]:.3f}–{template.span_s[1]:.3f} s and the trajectory {n:,} poses over "
                f"{time_s[0]:.3f}–{time_s[-1]:.3f} s (offset {time_offset_s:g} s removed): a template must have "
                f"the trajectory's times"
            )
        time_s = template.time_s
    height_m = world[:, 2] + _undulation_m(lon, lat, geoid_offset_m, geoid_grid)
    roll, pitch, heading = geodetic.ned_from_map_rotation(trajectory.rotations, convergence_deg)
    east_mps, north_mps = geodetic.true_from_grid(
        np.gradient(world[:, 0], time_s), np.gradient(world[:, 1], time_s), convergence_deg, scale
    )
    down_mps = -np.gradient(height_m, time_s)
    zeros = np.zeros(n)
    wander = template.wander_angle_rad if template is not None else zeros
    cos_w, sin_w = np.cos(wander), np.sin(wander)
    kept = {
        name: (getattr(template, name) if template is not None else zeros)
        for name in SBET_FIELDS[SBET_FIELDS.index("acceleration_x_mps2") :]
    }
    return SbetRecords(
        time_s=time_s,
        latitude_rad=np.deg2rad(lat),
        longitude_rad=np.deg2rad(lon),
        height_m=height_m,
        # The inverse of north = vx·cos α − vy·sin α, east = vx·sin α + vy·cos α (module docstring).
        velocity_x_mps=north_mps * cos_w + east_mps * sin_w,
        velocity_y_mps=-north_mps * sin_w + east_mps * cos_w,
        velocity_z_mps=down_mps,
        roll_rad=roll,
        pitch_rad=pitch,
        heading_rad=heading,
        wander_angle_rad=wander,
        **kept,
        source=f"from a trajectory in {map_crs.name}",
    )


def trajectory_to_smrmsg(
    trajectory: Trajectory,
    crs: Any,
    *,
    rate_hz: float | None = 1.0,
    time_offset_s: float = 0.0,
    geographic_crs: Any = None,
) -> SmrmsgRecords:
    """smrmsg records of a trajectory's 1-σ: the inverse of step 4 of :func:`sbet_to_trajectory`.

    Steps:

    1. the trajectory thinned to about ``rate_hz`` (:meth:`Trajectory.thinned`; POSPac writes 1 Hz; None keeps
       every pose);
    2. σx, σy back to the north, east RMS: the 2 × 2 system of step 4 solved exactly (its determinant is
       cos 2γ), a variance that comes out negative (σx, σy more unequal than the turn explains) set to 0;
    3. σz as the down RMS; σ roll, pitch, yaw in degrees to arc-minutes;
    4. velocity RMS: a trajectory has none; written as 0.

    Raises ValueError when the trajectory lacks ``sigma_xyz_m`` or ``sigma_rpy_deg``.
    """
    _check_time_offset(time_offset_s)
    if trajectory.sigma_xyz_m is None or trajectory.sigma_rpy_deg is None:
        raise ValueError("an smrmsg needs a trajectory with both sigma_xyz_m and sigma_rpy_deg")
    if rate_hz is not None:
        trajectory = trajectory.thinned(rate_hz)
    assert trajectory.sigma_xyz_m is not None and trajectory.sigma_rpy_deg is not None  # thinned keeps them
    _, _, _, _, convergence_deg, scale = _geodetic_of(trajectory, crs, geographic_crs)
    gamma = np.deg2rad(convergence_deg)
    c2, s2 = np.cos(gamma) ** 2, np.sin(gamma) ** 2
    var_x = (trajectory.sigma_xyz_m[:, 0] / scale) ** 2
    var_y = (trajectory.sigma_xyz_m[:, 1] / scale) ** 2
    det = c2 - s2  # c2² − s2² = (c2 − s2)(c2 + s2), and c2 + s2 = 1
    var_e = np.maximum((c2 * var_x - s2 * var_y) / det, 0.0)
    var_n = np.maximum((c2 * var_y - s2 * var_x) / det, 0.0)
    zeros = np.zeros(len(trajectory))
    arcmin = trajectory.sigma_rpy_deg * ARCMIN_PER_DEG
    return SmrmsgRecords(
        trajectory.time_s - time_offset_s,
        np.sqrt(var_n),
        np.sqrt(var_e),
        trajectory.sigma_xyz_m[:, 2],
        zeros,
        zeros,
        zeros,
        arcmin[:, 0],
        arcmin[:, 1],
        arcmin[:, 2],
    )


@dataclass(frozen=True)
class SbetOptions:
    """How an SBET trajectory is read beside a cloud: its smrmsg (the 1-σ columns), the map CRS (None: the
    cloud's own), and the geoid height N of z = h − N (or a grid PROJ reads)."""

    smrmsg_path: Path | None = None
    crs: str | None = None
    geoid_offset_m: float = 0.0
    geoid_grid: Path | None = None


def looks_like_sbet(path: str | Path) -> bool:
    """An SBET by its name (``*.out``, ``*sbet*``) or its content: binary, a whole number of 136-byte
    records, the first record's latitude and longitude in radians."""
    path = Path(path)
    if path.suffix.lower() == ".out" or "sbet" in path.name.lower():
        return True
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(SBET_RECORD_BYTES)
    except OSError:
        return False
    if size == 0 or size % SBET_RECORD_BYTES or len(head) < SBET_RECORD_BYTES:
        return False
    if b"," in head[:64] or head[:1] in (b"#", b"t"):  # a text trajectory
        return False
    first = np.frombuffer(head, "<f8")
    return bool(np.all(np.isfinite(first)) and abs(first[1]) <= np.pi / 2 and abs(first[2]) <= 2 * np.pi)
