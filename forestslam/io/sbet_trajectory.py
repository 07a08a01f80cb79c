"""An SBET (and its smrmsg) as a :class:`~forestslam.geometry.pose.Trajectory` in the cloud's map frame,
and back: positions and heights, grid heading through the meridian convergence, NED attitude to the
project's ENU convention (:mod:`forestslam.io.geodetic`), the 1-σ columns from the smrmsg. The file
layouts are in :mod:`forestslam.io.sbet`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import ConfigError, InputFormatError
from ..geometry.pose import Trajectory
from . import geodetic
from .sbet import (
    ARCMIN_PER_DEG,
    ATTITUDE_RMS_FIELDS,
    SBET_FIELDS,
    SBET_RECORD_BYTES,
    TIME_MATCH_S,
    SbetRecords,
    SmrmsgRecords,
    read_sbet,
    read_smrmsg,
    record_label,
)
from .trajectory import local_origin

Array = NDArray[np.float64]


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
            f"SBET {records.source or '(in memory)'}: {record_label(i, len(records), SBET_RECORD_BYTES)} at "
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
            np.column_stack([getattr(accuracy, name) for name in ATTITUDE_RMS_FIELDS]) / ARCMIN_PER_DEG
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
    # Velocities of the (corrected) positions: central differences (np.gradient: second order inside, one-sided
    # at the ends) of map x, y turned to true east, north by γ and k, and down = −dh/dt; then into the wander
    # frame below by the exact inverse of how io/sbet.py reads it (α = 0 without a template: x north, y east).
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
        # The inverse of the reader's north = vx·cos α − vy·sin α, east = vx·sin α + vy·cos α (io/sbet.py's
        # docstring; that sign of α is this project's reading, unchecked against a POSPac export).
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
    cloud's own), and the geoid height N of z = h − N (or a grid PROJ reads). ``geoid_offset_m`` None means
    not given: z = h, and the heights are compared with the ground the cloud shows (an explicit 0 says the
    cloud's heights are ellipsoidal too)."""

    smrmsg_path: Path | None = None
    crs: str | None = None
    geoid_offset_m: float | None = None
    geoid_grid: Path | None = None

    @property
    def heights_given(self) -> bool:
        """True when the user said how ellipsoidal heights become the cloud's (an offset, even 0, or a grid)."""
        return self.geoid_offset_m is not None or self.geoid_grid is not None

    def frame(self, crs: Any) -> "GeodeticFrame":
        """The frame of these options in the map CRS ``crs`` (``self.crs`` or the cloud's: the caller's choice)."""
        return GeodeticFrame(crs, self.geoid_offset_m or 0.0, self.geoid_grid)


@dataclass(frozen=True)
class GeodeticFrame:
    """Between an SBET's geodetic coordinates and the map frame: the projected CRS (an EPSG code, WKT, a pyproj
    CRS) and N of z = h − N, a constant or a geoid grid (not both)."""

    crs: Any
    geoid_offset_m: float = 0.0
    geoid_grid: Path | None = None


@dataclass(frozen=True, eq=False)
class SbetInput:
    """An SBET as read beside a cloud: its records (what the corrected SBET keeps its other fields from), the
    frame it was mapped with, and whether the user gave the geoid height (:attr:`SbetOptions.heights_given`)."""

    records: SbetRecords
    frame: GeodeticFrame
    heights_given: bool


def corrected_sbet(
    trajectory: Trajectory, frame: GeodeticFrame, template: SbetRecords | None, *, time_offset_s: float = 0.0
) -> SbetRecords:
    """The SBET records of a corrected trajectory (:func:`trajectory_to_sbet` in ``frame``): positions,
    attitude and velocities from the trajectory, the other fields from ``template`` (the input SBET, the same
    times), else 0."""
    return trajectory_to_sbet(
        trajectory,
        frame.crs,
        template=template,
        geoid_offset_m=frame.geoid_offset_m,
        geoid_grid=frame.geoid_grid,
        time_offset_s=time_offset_s,
    )


def sbet_pair(
    trajectory: Trajectory, frame: GeodeticFrame, *, rate_hz: float | None = None, smrmsg_rate_hz: float = 10.0
) -> tuple[SbetRecords, SmrmsgRecords]:
    """An SBET and its smrmsg of a trajectory with 1-σ columns, e.g. a simulated GNSS-IMU solution.

    ``rate_hz`` thins the SBET (None: every pose); ``smrmsg_rate_hz`` thins the accuracies (POSPac writes
    1 Hz; 10 Hz keeps a 1-σ that changes within seconds to about 1e-5 m when it is interpolated back).
    """
    sbet_trajectory = trajectory if rate_hz is None else trajectory.thinned(rate_hz)
    records = corrected_sbet(sbet_trajectory, frame, None)
    accuracy = trajectory_to_smrmsg(trajectory, frame.crs, rate_hz=smrmsg_rate_hz)
    return records, accuracy
