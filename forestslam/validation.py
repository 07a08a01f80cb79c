"""Every input checked before the long stages start: the cloud, the trajectory, and how they line up.

:func:`validate_inputs` runs, in order and in seconds,

1. the LAS/LAZ header: readable, points announced, ``gps_time`` stored, bounds finite and storable,
   a LAZ file complete to its chunk table (:func:`forestslam.io.las_header.check_survey_header`);
2. the trajectory, row by row: columns present, numbers finite, times strictly increasing, angles in
   range (:func:`forestslam.io.trajectory.read_trajectory`);
3. one look at the points (:func:`forestslam.io.survey_scan.scan_points`): whole for clouds up to 5 M points,
   else in windows spread over the file: every time finite, the time span, points outside the
   trajectory's span;
4. the two time spans overlap (:func:`forestslam.io.timebase.check_time_overlap`, which names GPS
   week seconds vs adjusted standard time, 1e9 s, leap seconds or a time zone as the likely cause);
5. the points lie near the trajectory at their times (the same coordinate system).

Each failure is one :class:`~forestslam.errors.InputFormatError` (or its :class:`TimeBaseError`)
saying what is wrong, where and what to do; findings that are no error (sampling rate, gaps, points
outside the span, a header contradicting its values) become plain-words ``notes``, and those that
deserve attention are logged as warnings too.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .config import Config
from .errors import InputFormatError
from .geometry.pose import Trajectory
from .io.las_header import LasInfo, check_survey_header, read_las_info
from .io.sbet import looks_like_sbet, read_sbet, read_smrmsg
from .io.sbet_trajectory import GeodeticFrame, SbetInput, SbetOptions, sbet_to_trajectory
from .io.survey_scan import PointScan, scan_points
from .io.timebase import TimeOverlap, check_time_overlap, classify_time_values, partial_overlap_cause
from .io.trajectory import read_trajectory, trajectory_summary

if TYPE_CHECKING:
    from .frontend.ground import GroundModel

__all__ = ["CheckedCloud", "CheckedInputs", "sbet_frame", "sbet_height_note", "validate_cloud", "validate_inputs"]

logger = logging.getLogger(__name__)

FAR_SHARE_WARNING = 0.02  # a larger share of the points beyond io.max_point_range_m is worth a warning
GAP_WARNING_S = 1.0  # trajectory gaps longer than this are worth a warning
LOW_RATE_WARNING_HZ = 10.0  # slower trajectories cannot follow a walking or driving scanner
MOUNT_HEIGHT_M = (0.3, 3.0)  # a scanner's height above the ground on a backpack, a vehicle, a tall mast
HEIGHT_MISMATCH_WARNING_M = 5.0  # an SBET sensor height this far outside MOUNT_HEIGHT_M: heights in two datums
_TIME_LABEL = {
    "week_seconds": "GPS week seconds",
    "adjusted_standard": "adjusted standard GPS time",
    "standard": "standard GPS time",
    "unknown": "an unrecognised time base",
}


@dataclass(frozen=True)
class CheckedCloud:
    """A survey cloud read and checked on its own (no trajectory): header facts, one look at the points,
    plain-words notes."""

    info: LasInfo
    scan: PointScan
    notes: tuple[str, ...]
    survey_path: Path

    def to_dict(self) -> dict[str, Any]:
        info, scan = self.info, self.scan
        return {
            "survey": {
                "path": str(self.survey_path),
                "points": info.point_count,
                "version": info.version,
                "point_format": info.point_format_id,
                "gps_time_type": info.gps_time_type,
                "mins_m": info.mins.tolist(),
                "maxs_m": info.maxs.tolist(),
                "time_span_s": list(scan.time_span_s) if scan.time_span_s else None,
                "times_read": "all" if scan.exact else "sampled",
                "points_read": scan.points_read,
                "has_crs": info.crs_wkt is not None,
            },
            "notes": list(self.notes),
        }


def validate_cloud(survey_path: str | Path, config: Config | None = None) -> CheckedCloud:
    """The checks of :func:`validate_inputs` that need no trajectory: the header, then one look at the
    points (times finite, their span, bounds against the header's)."""
    cfg = config if config is not None else Config()
    survey_path = Path(survey_path)
    info = read_las_info(survey_path)
    check_survey_header(info)
    scan = scan_points(survey_path, chunk_points=cfg.io.chunk_points)
    _check_point_times(scan)
    notes: list[str] = []
    _note_cloud(notes, info, scan, survey_path.name)
    return CheckedCloud(info, scan, tuple(notes), survey_path)


@dataclass(frozen=True)
class CheckedInputs:
    """The inputs of a correction, read and checked against each other.

    Attributes
    ----------
    info : the LAS/LAZ header facts.
    trajectory : the trajectory, times with ``io.time_offset_s`` added, positions around
        ``info.default_origin()``.
    scan : what one look at the points found (time span, counts, a spread sample).
    overlap : how the cloud's time span lies in the trajectory's.
    n_points_outside : points whose time lies outside the trajectory span (left uncorrected).
    points_outside_exact : False when ``n_points_outside`` is estimated from windows of a large file.
    notes : plain-words findings, e.g. ``"trajectory.csv: 13,254 poses at 200.0 Hz over 66.3 s"``.
    survey_path, trajectory_path : the files.
    sbet : the SBET's records and the frame they were mapped with, when the trajectory is an SBET.
    """

    info: LasInfo
    trajectory: Trajectory
    scan: PointScan
    overlap: TimeOverlap
    n_points_outside: int
    points_outside_exact: bool
    notes: tuple[str, ...]
    survey_path: Path
    trajectory_path: Path
    sbet: SbetInput | None = None

    @property
    def origin_m(self) -> np.ndarray:
        """(3,) local origin of the trajectory (and of every later coordinate), world metres."""
        return self.trajectory.origin_m

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary for ``report.json``: survey, trajectory, overlap, notes."""
        info, scan, o = self.info, self.scan, self.overlap
        return {
            "survey": {
                "path": str(self.survey_path),
                "points": info.point_count,
                "version": info.version,
                "point_format": info.point_format_id,
                "gps_time_type": info.gps_time_type,
                "mins_m": info.mins.tolist(),
                "maxs_m": info.maxs.tolist(),
                "time_span_s": list(scan.time_span_s) if scan.time_span_s else None,
                "times_read": "all" if scan.exact else "sampled",
                "points_read": scan.points_read,
                "points_outside_trajectory": self.n_points_outside,
                "points_outside_exact": self.points_outside_exact,
            },
            "trajectory": {"path": str(self.trajectory_path), **trajectory_summary(self.trajectory)},
            "overlap": {
                "overlap_span_s": list(o.overlap_span_s),
                "overlap_s": o.overlap_s,
                "cloud_fraction_covered": o.cloud_fraction_covered,
                "cloud_time_type": o.cloud_time_type,
                "trajectory_time_type": o.trajectory_time_type,
            },
            "notes": list(self.notes),
        }


def validate_inputs(
    survey_path: str | Path, trajectory_path: str | Path, config: Config | None = None, sbet: SbetOptions | None = None
) -> CheckedInputs:
    """Read and check a survey and its trajectory before any long work; raise on the first problem.

    Parameters
    ----------
    survey_path : LAS/LAZ cloud georeferenced with the trajectory.
    trajectory_path : trajectory CSV or TUM file.
    config : uses ``io.time_offset_s`` (added to trajectory times) and ``io.chunk_points``; defaults
        when None.

    Returns
    -------
    CheckedInputs

    Raises
    ------
    InputFormatError
        A file is missing, unreadable, truncated or malformed; the cloud has no points, no gps_time,
        non-finite times or a corrupt header; the points lie far from the trajectory.
    TimeBaseError
        The cloud's and the trajectory's time spans do not overlap (the message names both spans and
        the likely cause with the offset that would fix it).
    """
    cfg = config if config is not None else Config()
    survey_path, trajectory_path = Path(survey_path), Path(trajectory_path)
    # 1. The cloud's header.
    info = read_las_info(survey_path)
    check_survey_header(info)
    # 2. The trajectory, around the cloud's origin and in its time base.
    trajectory, sbet_input = _read_any_trajectory(trajectory_path, info, cfg, sbet)
    # 3. One look at the points: times finite, their span, points outside the trajectory's span.
    scan = scan_points(survey_path, span_s=trajectory.span_s, chunk_points=cfg.io.chunk_points)
    _check_point_times(scan)
    # The header counts points (check_survey_header) and every time read is finite; the span was given.
    assert scan.time_span_s is not None and scan.n_outside_span is not None
    # 4. The two time spans overlap.
    offset = cfg.io.time_offset_s
    shifted = f" (shifted by {offset:+.3f} s, io.time_offset_s)" if offset else ""
    overlap = check_time_overlap(
        scan.time_span_s,
        trajectory.span_s,
        cloud_time_type=info.gps_time_type,
        cloud_name=survey_path.name,
        trajectory_name=trajectory_path.name + shifted,
        applied_offset_s=offset,
    )
    # 5. The points lie near the trajectory: one coordinate system.
    far_share = _check_same_place(
        scan,
        trajectory,
        survey_path.name,
        trajectory_path.name,
        cfg.io.max_point_range_m,
        _crs_hint(sbet_input, sbet, info) if sbet_input is not None else None,
    )

    n_outside = (
        scan.n_outside_span if scan.exact else round(scan.n_outside_span / max(scan.points_read, 1) * info.point_count)
    )
    notes: list[str] = []
    _note_cloud(notes, info, scan, survey_path.name)
    _note_trajectory(notes, trajectory, trajectory_path.name, offset)
    _note_outside(notes, overlap, n_outside, scan.exact, info.point_count, survey_path.name)
    if far_share > FAR_SHARE_WARNING:
        _warn(
            notes,
            f"{survey_path.name}: {100 * far_share:.0f} % of the points looked at lie more than "
            f"{cfg.io.max_point_range_m:g} m from the scanner at their times (io.max_point_range_m); "
            "outliers, or parts of the cloud georeferenced with another trajectory",
        )
    return CheckedInputs(
        info,
        trajectory,
        scan,
        overlap,
        int(n_outside),
        scan.exact,
        tuple(notes),
        survey_path,
        trajectory_path,
        sbet_input,
    )


def _read_any_trajectory(
    path: Path, info: LasInfo, cfg: Config, sbet: SbetOptions | None
) -> tuple[Trajectory, SbetInput | None]:
    """CSV or TUM as the project writes them; an Applanix SBET (and its smrmsg), from geodetic to the
    cloud's CRS (or ``sbet.crs``) through pyproj, with its records and frame."""
    options = sbet or SbetOptions()
    if not looks_like_sbet(path):
        if options.smrmsg_path is not None:
            raise InputFormatError(
                f"--smrmsg {options.smrmsg_path.name} goes with an Applanix SBET trajectory (*.out), but "
                f"{path.name} is not one (no whole number of 136-byte records with latitude and longitude in "
                "radians); give the SBET as --trajectory, or leave --smrmsg out"
            )
        return read_trajectory(path, origin_m=info.default_origin(), time_offset_s=cfg.io.time_offset_s), None
    frame = sbet_frame(options, info, f"{path.name} is an SBET (latitude, longitude, ellipsoidal height)")
    records = read_sbet(path)
    smrmsg = read_smrmsg(options.smrmsg_path) if options.smrmsg_path is not None else None
    trajectory = sbet_to_trajectory(
        records,
        smrmsg,
        frame.crs,
        origin_m=info.default_origin(),
        geoid_offset_m=frame.geoid_offset_m,
        geoid_grid=frame.geoid_grid,
        time_offset_s=cfg.io.time_offset_s,
    )
    return trajectory, SbetInput(records, frame, options.heights_given)


def sbet_frame(options: SbetOptions, info: LasInfo, why: str) -> GeodeticFrame:
    """The frame of an SBET beside this cloud: ``options.crs``, else the cloud's CRS; refused (InputFormatError)
    when neither names one, ``why`` saying what needs it."""
    crs = options.crs or info.crs_wkt
    if crs is None:
        raise InputFormatError(
            f"{why} and {info.path.name} names no coordinate system to map it into: pass --crs (e.g. --crs EPSG:3067)"
        )
    return options.frame(crs)


def _crs_hint(sbet_input: SbetInput, options: SbetOptions | None, info: LasInfo) -> str:
    """Which CRS the SBET was mapped into and why, for the message of a trajectory far from the cloud."""
    from .io.geodetic import projected_crs

    name = projected_crs(sbet_input.frame.crs).name
    if options is None or options.crs is None:
        return f"; the SBET was mapped into {name}, the CRS {info.path.name} names"
    cloud = projected_crs(info.crs_wkt).name if info.crs_wkt else None
    named = f", while {info.path.name} names {cloud}" if cloud else ""
    return f"; the SBET was mapped into {name} (--crs {options.crs}){named}: check --crs"


# --- checks --------------------------------------------------------------------------------------------
def _check_point_times(scan: PointScan) -> None:
    if scan.n_nonfinite_time:
        n = scan.n_nonfinite_time
        share = "all" if n == scan.points_read else f"{n:,}"
        verb = "has" if n == 1 else "have"
        raise InputFormatError(
            f"{scan.path}: {share} of the {scan.points_read:,} points read {verb} a NaN or infinite gps_time "
            f"(the first is point {scan.first_nonfinite_index:,}), so they cannot be placed on the trajectory; "
            f"export the cloud again with valid times"
        )


def _check_same_place(
    scan: PointScan,
    trajectory: Trajectory,
    cloud_name: str,
    trajectory_name: str,
    max_range_m: float,
    crs_hint: str | None = None,
) -> float:
    """InputFormatError when the points lie a median farther than ``max_range_m`` from the scanner at their
    times (another CRS, an offset, another survey); else the share of the sampled points beyond it.
    ``crs_hint`` ends the message of an SBET (the CRS it was mapped into)."""
    t0, t1 = trajectory.span_s
    t = scan.sample_gps_time_s
    inside = (t >= t0) & (t <= t1)
    if not inside.any():
        return 0.0
    xyz_traj, _ = trajectory.interpolate(t[inside])
    distance = np.linalg.norm(scan.sample_xyz_m[inside] - xyz_traj, axis=1)
    median_m = float(np.median(distance))
    if median_m > max_range_m:
        world = trajectory.xyz_m[:, :2] + trajectory.origin_m[:2]
        raise InputFormatError(
            f"the points of {cloud_name} lie a median {median_m:,.0f} m from the {trajectory_name} positions at "
            f"the same times, beyond what a forest scanner sees (io.max_point_range_m = {max_range_m:g} m): the "
            f"trajectory (x {world[:, 0].min():.1f}"
            f"…{world[:, 0].max():.1f}, y {world[:, 1].min():.1f}…{world[:, 1].max():.1f}) and the cloud (x "
            f"{scan.xyz_min_m[0]:.1f}…{scan.xyz_max_m[0]:.1f}, y {scan.xyz_min_m[1]:.1f}…{scan.xyz_max_m[1]:.1f}) "
            f"are in different coordinate systems, shifted by an offset, or from different surveys; export the "
            f"trajectory in the cloud's coordinate system (check the CRS and any false easting or offset)"
            f"{crs_hint or ''}"
        )
    return float(np.mean(distance > max_range_m))


# --- the SBET's heights against the cloud's ground -----------------------------------------------------------
def sensor_height_above_ground_m(ground: "GroundModel", trajectory: Trajectory) -> tuple[float, int] | None:
    """(median height of the trajectory above the DTM, poses counted) over the poses above measured DTM
    nodes (those of ``ground.valid`` nearest to each pose); None when no pose is above one. One frame: the
    trajectory and the DTM around the same local origin."""
    xyz = trajectory.xyz_m
    j = np.floor((xyz[:, 0] - ground.x0_m) / ground.cell_m).astype(np.int64)
    i = np.floor((xyz[:, 1] - ground.y0_m) / ground.cell_m).astype(np.int64)
    ny, nx = ground.shape
    inside = (i >= 0) & (i < ny) & (j >= 0) & (j < nx)
    above = np.flatnonzero(inside)[ground.valid[i[inside], j[inside]]]
    if above.size == 0:
        return None
    height = xyz[above, 2] - ground.height_at(xyz[above, 0], xyz[above, 1])
    return float(np.median(height)), int(above.size)


def sbet_height_note(
    ground: "GroundModel", trajectory: Trajectory, trajectory_name: str, cloud_name: str
) -> str | None:
    """A warning when an SBET read without a geoid height puts the sensor implausibly high above (or below)
    the ground the cloud shows: beyond :data:`MOUNT_HEIGHT_M` by more than :data:`HEIGHT_MISMATCH_WARNING_M`
    (ellipsoidal SBET heights over an orthometric cloud, N ≈ 15–20 m in Finland); None when they agree.

    Costs no pass over the cloud: the front-end's DTM at the poses.
    """
    measured = sensor_height_above_ground_m(ground, trajectory)
    if measured is None:
        return None
    height_m, poses = measured
    low, high = MOUNT_HEIGHT_M
    mismatch_m = height_m - high if height_m > high else low - height_m if height_m < low else 0.0
    if mismatch_m <= HEIGHT_MISMATCH_WARNING_M:
        return None
    head = (
        f"LAS heights look orthometric: SBET ellipsoidal heights are {height_m:.1f} m above"
        if height_m > 0
        else f"LAS and SBET heights are in different datums: SBET heights are {-height_m:.1f} m below"
    )
    return (
        f"{head} the ground seen in the cloud ({trajectory_name} against {cloud_name}: the sensor's median "
        f"height above the DTM over {poses:,} poses, {mismatch_m:.1f} m outside the {low:g}–{high:g} m of a "
        f"scanner mount); pass --geoid-offset-m with the geoid height N of the survey's area (here about "
        f"{height_m - high:.1f} to {height_m - low:.1f} m), or --geoid-offset-m 0 if the cloud's heights are "
        "ellipsoidal too"
    )


# --- notes ---------------------------------------------------------------------------------------------
def _note_cloud(notes: list[str], info: LasInfo, scan: PointScan, name: str) -> None:
    assert scan.time_span_s is not None  # _check_point_times passed
    t0, t1 = scan.time_span_s
    how = "" if scan.exact else f" (from {scan.points_read:,} points in windows spread over the file)"
    _note(
        notes,
        f"{name}: {info.point_count:,} points, LAS {info.version} point format {info.point_format_id}, "
        f"times {t0:.3f}–{t1:.3f} s ({t1 - t0:.1f} s){how}",
    )
    values_type = classify_time_values(t0, t1)
    if values_type not in ("unknown", info.gps_time_type):
        _warn(
            notes,
            f"{name}: the header declares {_TIME_LABEL[info.gps_time_type]}, but the times look like "
            f"{_TIME_LABEL[values_type]}; the values were trusted",
        )
    stale = scan.stale_bounds(info)
    if stale:
        _warn(
            notes,
            f"{name}: points lie outside the header's {', '.join(stale)} bounds by more than 1 m; the "
            f"header is stale (harmless here, but tools that trust it may clip the cloud)",
        )


def _note_trajectory(notes: list[str], trajectory: Trajectory, name: str, time_offset_s: float) -> None:
    s = trajectory_summary(trajectory)
    sigma = "with 1-sigma columns" if trajectory.sigma_xyz_m is not None else "without 1-sigma columns"
    _note(
        notes,
        f"{name}: {s['n_samples']:,} poses at {s['rate_hz']:.1f} Hz over {s['duration_s']:.1f} s, "
        f"path {s['path_length_m']:.1f} m, {sigma}",
    )
    if time_offset_s:
        _note(notes, f"{name}: times shifted by {time_offset_s:+.3f} s (io.time_offset_s) to meet the cloud's")
    if s["rate_hz"] < LOW_RATE_WARNING_HZ:
        _warn(
            notes,
            f"{name}: sampled at only {s['rate_hz']:.2f} Hz, too slow to follow the scanner's motion "
            f"between poses; export it at 50 Hz or more if the processing software allows",
        )
    gaps = s["gaps"]
    if gaps:
        longest = max(gaps, key=lambda g: g["length_s"])
        text = (
            f"{name}: {len(gaps)} gap{'s' if len(gaps) > 1 else ''} longer than 5 sampling intervals, the "
            f"longest {longest['length_s']:.3f} s from {longest['start_s']:.3f} s; poses across a gap are "
            f"interpolated in a straight line"
        )
        if longest["length_s"] > GAP_WARNING_S:
            _warn(notes, text)
        else:
            _note(notes, text)


def _note_outside(
    notes: list[str], overlap: TimeOverlap, n_outside: int, exact: bool, n_points: int, name: str
) -> None:
    if n_outside == 0:
        return
    r0, r1 = overlap.trajectory_span_s
    about = "" if exact else "about "
    text = (
        f"{name}: {about}{n_outside:,} points ({100 * n_outside / n_points:.1f} %) lie outside the trajectory "
        f"span {r0:.3f}–{r1:.3f} s and will be left where they are"
    )
    cause = partial_overlap_cause(overlap)
    _warn(notes, f"{text}; {cause}" if cause else text)


def _note(notes: list[str], text: str) -> None:
    notes.append(text)
    logger.info("%s", text)


def _warn(notes: list[str], text: str) -> None:
    """A note worth the user's attention: also a logged warning."""
    notes.append(text)
    logger.warning("%s", text)
