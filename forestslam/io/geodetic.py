"""Geodetic ↔ map frame for GNSS-IMU solutions: positions, heights, directions and attitude.

A GNSS-IMU solution (an SBET) gives latitude, longitude and ellipsoidal height, and an attitude against the
local level north-east-down with the heading from true north. forestslam works in a projected map frame, x
east (easting), y north (northing), z up, with the body x forward, y left, z up (:mod:`forestslam.geometry.pose`).
Between the two:

* positions: pyproj from the geographic CRS (by default the projected CRS's own, ETRS89 for EPSG:3067) to the
  projected one, ``always_xy`` (longitude, latitude in; easting, northing out);
* heights: ``z = h − N``, h the ellipsoidal height, N a geoid undulation, constant or read from a geoid grid;
  N = 0 keeps z ellipsoidal;
* directions: a conformal projection keeps angles but turns them. Grid north differs from true north by the
  meridian convergence γ, PROJ's sign (checked in the tests): γ is the angle from true north clockwise to grid
  north, positive east of the central meridian in the northern hemisphere, γ ≈ (λ − λ0)·sin φ. A direction
  whose true azimuth is A has grid azimuth A − γ. Lengths scale by the point scale factor k;
* attitude: see :func:`map_rotation_from_ned`.

Hand computation at x = 385 000, y = 6 790 000 in EPSG:3067 (TM35FIN, λ0 = 27°E, GRS 80): that point is at
24.858157°E, 61.227391°N, so Δλ = −2.141843° and γ ≈ Δλ·sin φ = −2.141843°·0.876537 = −1.877405°. The
next term of the series, a factor 1 + Δλ²cos²φ(1 + 3η² + 2η⁴)/3 with η² = e′²cos²φ = 0.001561, is 1.000108:
γ = −1.877608°, as PROJ gives it. True north there points 1.8776° east of grid north, so a vehicle heading
true north drives at grid azimuth +1.8776°, yaw 88.1224° in the project's terms.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS, Proj, Transformer
from pyproj.exceptions import CRSError, ProjError
from scipy.spatial.transform import Rotation

from ..errors import ConfigError, InputFormatError
from ..geometry.pose import rotation_from_rpy_deg, rpy_deg_from_rotation

Array = NDArray[np.float64]


# --- coordinate reference systems ----------------------------------------------------------------------
def projected_crs(crs: Any) -> CRS:
    """``crs`` (an EPSG code like ``"EPSG:3067"`` or 3067, WKT, a PROJ string or a pyproj CRS) as a projected CRS.

    Raises :class:`ConfigError` when pyproj cannot read it or when it is not projected (a map frame in metres
    is what the trajectory needs).
    """
    try:
        parsed = CRS.from_user_input(crs)
    except CRSError as exc:
        raise ConfigError(f"cannot read the coordinate reference system {crs!r}: {exc}") from None
    if not parsed.is_projected:
        raise ConfigError(
            f"the coordinate reference system {parsed.name!r} is not projected; the trajectory needs a map frame "
            f"in metres (e.g. EPSG:3067 ETRS89 / TM35FIN)"
        )
    return parsed


def geographic_crs_of(crs: CRS, geographic_crs: Any = None) -> CRS:
    """The geographic CRS the solution's latitudes and longitudes are in: ``geographic_crs`` when given
    (e.g. EPSG:4937 ETRS89 3-D, EPSG:4979 WGS 84 3-D), else the projected CRS's own geodetic CRS.

    Between WGS 84 and ETRS89 pyproj applies no shift (both are datum ensembles, good to a metre or so); a
    solution in a current ITRF frame needs its epoch transformation to ETRS89 before it comes here.
    """
    if geographic_crs is None:
        base = crs.geodetic_crs
        if base is None:  # pragma: no cover - every projected CRS has one
            raise ConfigError(f"the coordinate reference system {crs.name!r} has no geographic base")
        return base
    try:
        parsed = CRS.from_user_input(geographic_crs)
    except CRSError as exc:
        raise ConfigError(f"cannot read the geographic coordinate reference system {geographic_crs!r}: {exc}") from None
    if not parsed.is_geographic:
        raise ConfigError(f"{parsed.name!r} is not a geographic coordinate reference system (latitude, longitude)")
    return parsed


# --- positions -----------------------------------------------------------------------------------------
def map_from_geodetic(
    longitude_deg: ArrayLike, latitude_deg: ArrayLike, crs: CRS, *, geographic_crs: Any = None
) -> tuple[Array, Array]:
    """Easting, northing (n,) metres in ``crs`` of geographic longitudes, latitudes (n,) degrees.

    Points pyproj cannot project come back as infinity; the caller names the file and the record.
    """
    transformer = Transformer.from_crs(geographic_crs_of(crs, geographic_crs), crs, always_xy=True)
    x, y = transformer.transform(np.asarray(longitude_deg, dtype=np.float64), np.asarray(latitude_deg, np.float64))
    return np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)


def geodetic_from_map(x_m: ArrayLike, y_m: ArrayLike, crs: CRS, *, geographic_crs: Any = None) -> tuple[Array, Array]:
    """Longitude, latitude (n,) degrees of easting, northing (n,) metres in ``crs``: the inverse of
    :func:`map_from_geodetic`."""
    transformer = Transformer.from_crs(crs, geographic_crs_of(crs, geographic_crs), always_xy=True)
    lon, lat = transformer.transform(np.asarray(x_m, dtype=np.float64), np.asarray(y_m, dtype=np.float64))
    return np.asarray(lon, dtype=np.float64), np.asarray(lat, dtype=np.float64)


def grid_factors(longitude_deg: ArrayLike, latitude_deg: ArrayLike, crs: CRS) -> tuple[Array, Array]:
    """Meridian convergence γ (n,) degrees and point scale factor k (n,) of ``crs`` at geographic positions.

    γ in PROJ's sign, the angle from true north clockwise to grid north (see the module docstring); k the ratio
    of a short map distance to the true one (a conformal projection: the same in every direction). Positions
    are in the CRS's own geographic base; in another datum (WGS 84 for ETRS89) they differ by under a metre,
    which moves γ by about 1e-5°.
    """
    factors = Proj(crs).get_factors(
        np.asarray(longitude_deg, dtype=np.float64), np.asarray(latitude_deg, dtype=np.float64), errcheck=False
    )
    return (
        np.asarray(factors.meridian_convergence, dtype=np.float64),
        np.asarray(factors.parallel_scale, dtype=np.float64),
    )


def meridian_convergence_deg(longitude_deg: ArrayLike, latitude_deg: ArrayLike, crs: CRS) -> Array:
    """Meridian convergence γ (n,) degrees of ``crs`` at geographic positions (see :func:`grid_factors`)."""
    return grid_factors(longitude_deg, latitude_deg, crs)[0]


# --- heights -------------------------------------------------------------------------------------------
def geoid_undulation_m(longitude_deg: ArrayLike, latitude_deg: ArrayLike, grid: str | Path) -> Array:
    """Geoid undulation N (n,) metres, interpolated in a geoid grid PROJ reads (GeoTIFF, GTX, a PROJ grid name).

    Steps:

    1. PROJ's ``vgridshift`` with ``multiplier=1`` adds the grid's value to the height it is given
       (z_out = z_in + N, checked in the tests on a grid written by hand);
    2. given z = 0 it returns N itself.

    Raises :class:`InputFormatError` when PROJ cannot open the grid or a position lies outside it.
    """
    lon = np.atleast_1d(np.asarray(longitude_deg, dtype=np.float64))
    lat = np.atleast_1d(np.asarray(latitude_deg, dtype=np.float64))
    pipeline = (
        "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad "
        f"+step +proj=vgridshift +grids={grid} +multiplier=1 +step +proj=unitconvert +xy_in=rad +xy_out=deg"
    )
    try:
        transformer = Transformer.from_pipeline(pipeline)
    except ProjError as exc:
        raise InputFormatError(f"cannot open the geoid grid {grid}: {exc}") from None
    _, _, undulation = transformer.transform(lon, lat, np.zeros_like(lon))
    undulation = np.asarray(undulation, dtype=np.float64)
    bad = np.flatnonzero(~np.isfinite(undulation))
    if bad.size:
        i = bad[0]
        raise InputFormatError(
            f"the geoid grid {grid} does not cover {bad.size:,} of {lon.size:,} positions, the first at "
            f"{lat[i]:.6f}°N {lon[i]:.6f}°E; choose a grid for the survey's area"
        )
    return undulation


# --- directions ----------------------------------------------------------------------------------------
def grid_from_true(
    east: ArrayLike, north: ArrayLike, convergence_deg: ArrayLike, scale: ArrayLike = 1.0
) -> tuple[Array, Array]:
    """Map components (x, y) of horizontal vectors given true east, north components: turned by γ and scaled by k.

    A vector at true azimuth A lies at grid azimuth A − γ: x = k(e·cos γ − n·sin γ), y = k(n·cos γ + e·sin γ).
    """
    gamma = np.deg2rad(np.asarray(convergence_deg, dtype=np.float64))
    e, n, k = np.asarray(east, np.float64), np.asarray(north, np.float64), np.asarray(scale, np.float64)
    c, s = np.cos(gamma), np.sin(gamma)
    return k * (e * c - n * s), k * (n * c + e * s)


def true_from_grid(
    x: ArrayLike, y: ArrayLike, convergence_deg: ArrayLike, scale: ArrayLike = 1.0
) -> tuple[Array, Array]:
    """True east, north components of horizontal vectors given in the map frame: the inverse of
    :func:`grid_from_true`."""
    gamma = np.deg2rad(np.asarray(convergence_deg, dtype=np.float64))
    gx, gy, k = np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(scale, np.float64)
    c, s = np.cos(gamma), np.sin(gamma)
    return (gx * c + gy * s) / k, (gy * c - gx * s) / k


# --- attitude ------------------------------------------------------------------------------------------
def map_rpy_deg_from_ned(
    roll_rad: ArrayLike, pitch_rad: ArrayLike, heading_rad: ArrayLike, convergence_deg: ArrayLike
) -> Array:
    """The project's (roll, pitch, yaw) (n, 3) degrees of NED attitudes: (φ, −θ, 90° − ψ + γ).

    The NED attitude: body x forward, y right, z down; R_ned_body = Rz(ψ)·Ry(θ)·Rx(φ), heading ψ from true
    north clockwise seen from above, pitch θ nose up, roll φ right side down (SBET, aerospace convention).
    Derivation, frames as the components of one vector:

    1. local level east-north-up from north-east-down: v_enu = A·v_ned, A = [[0,1,0],[1,0,0],[0,0,−1]]
       = Rz(90°)·Rx(180°);
    2. the project's body (forward, left, up) from the NED body (forward, right, down): v_frd = B·v_flu,
       B = diag(1, −1, −1) = Rx(180°);
    3. the map frame from the local level: a direction at true azimuth a has grid azimuth a − γ, i.e. it
       turns by +γ counter-clockwise seen from above: v_map = Rz(γ)·v_enu;
    4. R_map_body = Rz(γ)·A·R_ned_body·B = Rz(γ)·Rz(90°)·[Rx(180°)·Rz(ψ)Ry(θ)Rx(φ)·Rx(180°)], and turning
       about x by 180° on both sides flips the sign of the rotations about y and z:
       R_map_body = Rz(90° − ψ + γ)·Ry(−θ)·Rx(φ), the project's Rz(yaw)·Ry(pitch)·Rx(roll).

    So heading 90° (east) with γ = 0 gives yaw 0, the body's forward axis along the map's x (east); a nose-up
    SBET pitch is a negative project pitch (the project's y points left). The map frame's z is taken as each
    pose's local vertical; the projection's scale changes no angle.
    """
    roll = np.rad2deg(np.asarray(roll_rad, dtype=np.float64))
    pitch = np.rad2deg(np.asarray(pitch_rad, dtype=np.float64))
    heading = np.rad2deg(np.asarray(heading_rad, dtype=np.float64))
    gamma = np.asarray(convergence_deg, dtype=np.float64)
    # Yaw wrapped to (−180, 180] as the trajectory files write it; the rotation is the same either way.
    yaw = 180.0 - np.mod(180.0 - (90.0 - heading + gamma), 360.0)
    return np.stack(np.broadcast_arrays(roll, -pitch, yaw), axis=-1)


def map_rotation_from_ned(
    roll_rad: ArrayLike, pitch_rad: ArrayLike, heading_rad: ArrayLike, convergence_deg: ArrayLike
) -> Rotation:
    """Body→map rotations of NED attitudes (see :func:`map_rpy_deg_from_ned` for the derivation)."""
    return rotation_from_rpy_deg(map_rpy_deg_from_ned(roll_rad, pitch_rad, heading_rad, convergence_deg))


def ned_from_map_rotation(rotation: Rotation, convergence_deg: ArrayLike) -> tuple[Array, Array, Array]:
    """NED roll, pitch, heading (n,) radians of body→map rotations: the inverse of :func:`map_rotation_from_ned`.

    Heading in [0, 2π), roll in (−π, π], pitch in [−π/2, π/2].
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # gimbal lock at pitch ±90°: still the same rotation
        rpy = np.atleast_2d(rpy_deg_from_rotation(rotation))
    gamma = np.asarray(convergence_deg, dtype=np.float64)
    heading_deg = np.mod(90.0 - rpy[:, 2] + gamma, 360.0)
    heading_deg = np.where(heading_deg >= 360.0, 0.0, heading_deg)  # mod can round up to 360 exactly
    return np.deg2rad(rpy[:, 0]), np.deg2rad(-rpy[:, 1]), np.deg2rad(heading_deg)
