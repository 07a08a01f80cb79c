"""The whole re-simulation of a real cloud: the survey, its GNSS-IMU error, its summary and its files."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ...config import Config
from ...geometry.pose import Trajectory, reproject_points
from ..forest import Terrain
from ..gnss import navigation_with_degradation
from ..scene import GnssSection
from .lanes import drive_route, ground_from_cloud, plan_lanes, plan_route
from .params import ResimulationParams
from .profiler import scan_lanes
from .reference import empty_reference, reference_stems

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
Points3 = NDArray[np.float64]  # (n, 3) metres

GPS_WEEK_S = 604800.0
ADJUSTED_STANDARD_OFFSET_S = 1e9
RESIMULATED_FILES = ("survey.laz", "trajectory.csv", "truth_trajectory.csv", "reference_stems.csv", "resimulation.json")


@dataclass(frozen=True)
class ResimulatedSurvey:
    """A re-simulated survey of a real cloud, local coordinates around ``origin_m``.

    Attributes
    ----------
    xyz_m : (n, 3) points georeferenced with ``navigation`` (the erroneous trajectory).
    gps_time_s : (n,) time of each point's profile, adjusted standard GPS time, sorted.
    true_xyz_m : (n, 3) the same points where they really are: rows ``real_index`` of the input cloud.
    real_index : (n,) row of each point in the input cloud (a point seen from two lanes appears twice).
    lane : (n,) lane each point was seen from, 0 = first driven.
    lane_y_m : (lanes,) y of each lane, local metres.
    lane_time_s : (lanes, 2) start and end time of each lane's straight (where it scans).
    truth, navigation : the platform's true trajectory and the GNSS-IMU solution (with 1-σ columns).
    ground : the ground the platform walked on (the cloud's DTM, smoothed).
    reference : the stems forestslam's front-end finds in the true points (``id, x, y, z, dbh``, ...).
    injected_error : per trajectory sample, ``dxyz_m`` (n, 3), ``drpy_deg`` (n, 3), ``canopy`` and
        ``envelope`` (0 open … 1 canopy).
    cloud_bounds_m : (xmin, ymin, xmax, ymax) of the input cloud, local metres.
    summary : counts and error statistics, JSON-ready.
    """

    params: ResimulationParams
    seed: int
    origin_m: F64
    xyz_m: Points3
    gps_time_s: F64
    true_xyz_m: Points3
    real_index: I64
    lane: NDArray[np.uint8]
    lane_y_m: F64
    lane_time_s: F64
    truth: Trajectory
    navigation: Trajectory
    ground: Terrain
    reference: dict[str, np.ndarray]
    injected_error: dict[str, F64]
    cloud_bounds_m: tuple[float, float, float, float]
    summary: dict

    def over_cloud(self) -> NDArray[np.bool_]:
        """(samples,) True where the platform is on a lane within the cloud's x extent: stems in view
        (lanes along the cloud's edges count, though they lie outside its y extent)."""
        t, x = self.truth.time_s, self.truth.xyz_m[:, 0]
        xmin, _, xmax, _ = self.cloud_bounds_m
        on_lane = np.zeros(len(t), bool)
        for t_start, t_end in self.lane_time_s:
            on_lane |= (t >= t_start) & (t <= t_end)
        return on_lane & (x >= xmin) & (x <= xmax)


# --- 4. GNSS-IMU error ------------------------------------------------------------------------------
def canopy_over_cloud(xy_m: F64, bounds_m: tuple[float, float, float, float], margin_m: float) -> F64:
    """1 where the platform is under the stand's canopy (the cloud's extent grown by ``margin_m``), else 0."""
    xmin, ymin, xmax, ymax = bounds_m
    inside = (
        (xy_m[:, 0] >= xmin - margin_m)
        & (xy_m[:, 0] <= xmax + margin_m)
        & (xy_m[:, 1] >= ymin - margin_m)
        & (xy_m[:, 1] <= ymax + margin_m)
    )
    return inside.astype(np.float64)


def navigation_over_canopy(
    truth: Trajectory, canopy: F64, gnss: GnssSection, rng: np.random.Generator
) -> tuple[Trajectory, dict[str, F64]]:
    """The erroneous trajectory a GNSS-IMU delivers, as :func:`forestslam.simulate.gnss.navigation_solution`
    builds it, with the canopy given per sample (0 open … 1 closed) instead of from simulated crowns.

    Returns the trajectory (with reported 1-σ columns) and the injected errors per sample.
    """
    nav, injected = navigation_with_degradation(truth, canopy, gnss, rng)
    return nav, {**injected, "canopy": canopy}


# --- 5. the whole re-simulation ----------------------------------------------------------------------
def resimulate(
    xyz_m: Points3,
    seed: int,
    params: ResimulationParams | None = None,
    *,
    reference_config: Config | None = None,
    with_reference: bool = True,
) -> ResimulatedSurvey:
    """Re-simulate an MLS survey of a real cloud taken as the true world.

    Parameters
    ----------
    xyz_m : (n, 3) float64 the real cloud in local metres (any frame with z up; x along the lanes).
    seed : seeds the GNSS-IMU error, the only random part (the same seed gives the same survey).
    params : layout, scanner and GNSS parameters; defaults when None.
    reference_config : configuration of the front-end that finds the reference stems (default config).
    with_reference : find the reference stems (the front-end on the true points costs a few seconds).

    Returns
    -------
    ResimulatedSurvey
    """
    started = time.perf_counter()
    p = params if params is not None else ResimulationParams()
    xyz_m = _checked_cloud(xyz_m)
    rng = np.random.default_rng(seed)
    lo, hi = xyz_m.min(axis=0), xyz_m.max(axis=0)
    bounds = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
    t0 = p.gps_week * GPS_WEEK_S + p.start_sow_s - ADJUSTED_STANDARD_OFFSET_S

    # 1-2. Ground, lanes, route, truth trajectory.
    ground = ground_from_cloud(xyz_m)
    lane_y = plan_lanes(xyz_m, ground, p)
    route = plan_route(bounds, lane_y, p)
    truth, spans = drive_route(route, ground, p, t0)
    # 3. Scan each lane: its profiles' times, the scanner there, the points it sees.
    real_index, gps_time, lane_of = scan_lanes(xyz_m, truth, spans, t0, p)
    true_xyz = xyz_m[real_index]
    # 4. What the GNSS-IMU makes of the truth.
    canopy = canopy_over_cloud(truth.xyz_m[:, :2], bounds, p.canopy_margin_m)
    navigation, injected = navigation_over_canopy(truth, canopy, p.gnss, rng)
    # 5. Georeference with the erroneous trajectory, as the survey's own processing does.
    xyz_err = reproject_points(true_xyz, gps_time, truth, navigation)
    origin = np.asarray(p.origin_m, dtype=np.float64)
    reference = (
        reference_stems(xyz_m[np.unique(real_index)], origin, reference_config) if with_reference else empty_reference()
    )
    survey = ResimulatedSurvey(
        p,
        seed,
        origin,
        xyz_err,
        gps_time,
        true_xyz,
        real_index,
        lane_of,
        lane_y,
        spans,
        truth,
        navigation,
        ground,
        reference,
        injected,
        bounds,
        {},
    )
    summary = summarize(survey, n_real=len(xyz_m))
    summary["generation_time_s"] = round(time.perf_counter() - started, 2)
    return dataclasses.replace(survey, summary=summary)


def _checked_cloud(xyz_m: Points3) -> Points3:
    """The real cloud as a contiguous (n, 3) float64 array, n > 0."""
    xyz_m = np.ascontiguousarray(xyz_m, dtype=np.float64)
    if xyz_m.ndim != 2 or xyz_m.shape[1] != 3 or len(xyz_m) == 0:
        raise ValueError(f"the real cloud must be a non-empty (n, 3) array, got shape {xyz_m.shape}")
    return xyz_m


def summarize(survey: ResimulatedSurvey, n_real: int) -> dict:
    """Counts and error statistics of a re-simulated survey."""
    dxyz = survey.injected_error["dxyz_m"]
    over = survey.over_cloud()
    err_h = np.hypot(dxyz[:, 0], dxyz[:, 1])
    per_lane = np.bincount(survey.lane, minlength=len(survey.lane_y_m))
    ref = survey.reference
    dt = 1.0 / survey.params.rate_hz
    return {
        "points": int(len(survey.gps_time_s)),
        "real_points": int(n_real),
        "real_points_seen": int(len(np.unique(survey.real_index))),
        "duration_s": round(float(survey.truth.time_s[-1] - survey.truth.time_s[0]), 2),
        "time_over_cloud_s": round(float(over.sum() * dt), 2),
        "poses": len(survey.truth),
        "lanes": int(len(survey.lane_y_m)),
        "lane_y_m": [round(float(y), 3) for y in survey.lane_y_m],
        "points_per_lane": [int(c) for c in per_lane],
        "cloud_bounds_m": [round(float(b), 3) for b in survey.cloud_bounds_m],
        "reference_stems": int(len(ref["id"])),
        "reference_stems_dbh_ge_10cm": int(np.count_nonzero(ref["dbh"] >= 0.10)),
        "horizontal_error_over_cloud_m": (
            {"mean": round(float(err_h[over].mean()), 4), "max": round(float(err_h[over].max()), 4)}
            if over.any()
            else None
        ),
        "horizontal_error_m": {"mean": round(float(err_h.mean()), 4), "max": round(float(err_h.max()), 4)},
        "heading_error_deg_max": round(float(np.abs(survey.injected_error["drpy_deg"][:, 2]).max()), 4),
    }


# --- files ------------------------------------------------------------------------------------------
def save_resimulated(outdir: str | Path, survey: ResimulatedSurvey) -> dict[str, Path]:
    """Write the survey as a field campaign's files, ready for ``forestslam correct``.

    ``survey.laz`` (LAS 1.4, point format 6, EPSG:3067, gps_time in adjusted standard GPS time, a
    ``lane`` extra dimension), ``trajectory.csv`` (the GNSS-IMU solution with its 1-σ columns),
    ``truth_trajectory.csv``, ``reference_stems.csv`` (stems found by the front-end in the true points,
    see :func:`reference_stems`; only a header when re-simulated ``with_reference=False``) and
    ``resimulation.json`` (parameters, seed, summary). Trajectories are in adjusted standard GPS time
    too, as the simulator writes them. The folder must exist.

    Returns the written paths by file name.
    """
    from ...io.crs import EPSG_3067_WKT
    from ...io.jsonio import write_json
    from ...io.las_write import write_points
    from ...io.stems_table import write_stem_table
    from ...io.trajectory import write_trajectory

    outdir = Path(outdir)
    paths = {name: outdir / name for name in RESIMULATED_FILES}
    write_points(
        paths["survey.laz"],
        survey.xyz_m + survey.origin_m,
        gps_time_s=survey.gps_time_s,
        gps_time_type="adjusted_standard",
        point_format_id=6,
        version="1.4",
        offsets=np.floor(survey.origin_m / 1000.0) * 1000.0,
        crs_wkt=EPSG_3067_WKT,
        extra_fields={"lane": survey.lane},
        system_identifier="forestslam resimulate",
    )
    write_trajectory(paths["trajectory.csv"], survey.navigation)
    write_trajectory(paths["truth_trajectory.csv"], survey.truth, include_sigmas=False)
    write_stem_table(paths["reference_stems.csv"], survey.reference, origin_m=survey.origin_m)
    write_json(
        paths["resimulation.json"],
        {
            "params": dataclasses.asdict(survey.params),
            "seed": survey.seed,
            "origin_m": survey.origin_m,
            "time_base": {
                "cloud": "adjusted_standard",
                "trajectory": "adjusted_standard",
                "gps_week": survey.params.gps_week,
            },
            "reference": "stems found by forestslam's front-end in the true kept points (reference_stems)",
            "summary": survey.summary,
        },
    )
    return paths
