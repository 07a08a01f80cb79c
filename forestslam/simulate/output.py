"""Write a simulated survey as a field campaign's files: the cloud, the trajectories, the reference."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ..geometry.pose import Trajectory
from ..io.crs import EPSG_3067_WKT
from ..io.jsonio import write_json
from ..io.las_write import write_points
from ..io.sbet import write_sbet, write_smrmsg
from ..io.sbet_trajectory import GeodeticFrame, sbet_pair
from ..io.stems_table import write_stem_table
from ..io.timebase import adjusted_standard_to_week_seconds
from ..io.trajectory import write_trajectory
from .survey import SimulatedSurvey

SURVEY_FILES = (
    "survey.laz",
    "trajectory.csv",
    "trajectory_sbet.out",
    "smrmsg.out",
    "truth_trajectory.csv",
    "reference_stems.csv",
    "scene.json",
)


def _in_time_base(traj: Trajectory, time_base: str, gps_week: int) -> Trajectory:
    if time_base == "adjusted_standard":
        return traj
    sow, _ = adjusted_standard_to_week_seconds(traj.time_s, gps_week)
    return Trajectory(sow, traj.xyz_m, traj.quat_xyzw, traj.origin_m, traj.sigma_xyz_m, traj.sigma_rpy_deg)


def write_sbet_pair(
    sbet_path: Path, smrmsg_path: Path, trajectory: Trajectory, *, rate_hz: float | None = None
) -> tuple[Path, Path]:
    """The GNSS-IMU solution as a field crew gets it from POSPac: an SBET (latitude, longitude, ellipsoidal
    height, true heading; every pose, or thinned to ``rate_hz``) and its smrmsg (the 1-σ at 10 Hz), through
    the pyproj path ``correct`` reads them back with (EPSG:3067, the CRS of the survey's LAS). The simulated
    heights are ellipsoidal in the LAS too (N = 0), so the pair is corrected without --geoid-offset-m."""
    records, accuracy = sbet_pair(trajectory, GeodeticFrame(EPSG_3067_WKT), rate_hz=rate_hz)
    return write_sbet(sbet_path, records), write_smrmsg(smrmsg_path, accuracy)


def save_survey(outdir: str | Path, survey: SimulatedSurvey) -> dict[str, Path]:
    """Write ``survey.laz`` (LAS 1.4, point format 6, EPSG:3067), ``trajectory.csv`` (the GNSS-IMU
    solution with its 1-σ columns) and the same solution as ``trajectory_sbet.out`` + ``smrmsg.out``
    (:func:`write_sbet_pair`), ``truth_trajectory.csv``, ``reference_stems.csv`` and ``scene.json``.

    Returns the written paths by file name. The folder must exist.
    """
    outdir = Path(outdir)
    out = survey.scene.output
    fields = {k: survey.fields[k] for k in ("intensity", "return_number", "number_of_returns")}
    extra = {k: survey.fields[k] for k in ("truth_class", "truth_tree")} if out.truth_labels else {}
    paths = {name: outdir / name for name in SURVEY_FILES}
    write_points(
        paths["survey.laz"],
        survey.xyz_m + survey.origin_m,
        gps_time_s=survey.gps_time_s,
        gps_time_type="adjusted_standard",
        point_format_id=6,
        version="1.4",
        offsets=np.floor(survey.origin_m / 1000.0) * 1000.0,
        crs_wkt=EPSG_3067_WKT,
        fields=fields,
        extra_fields=extra,
        system_identifier="forestslam simulate",
    )
    navigation = _in_time_base(survey.navigation, out.trajectory_time_base, out.gps_week)
    write_trajectory(paths["trajectory.csv"], navigation)
    write_sbet_pair(paths["trajectory_sbet.out"], paths["smrmsg.out"], navigation)
    write_trajectory(
        paths["truth_trajectory.csv"],
        _in_time_base(survey.truth, out.trajectory_time_base, out.gps_week),
        include_sigmas=False,
    )
    write_stem_table(paths["reference_stems.csv"], survey.reference, origin_m=survey.origin_m)
    write_json(
        paths["scene.json"],
        {
            "scene": dataclasses.asdict(survey.scene),
            "seed": survey.seed,
            "origin_m": survey.origin_m,
            "time_base": {
                "cloud": "adjusted_standard",
                "trajectory": out.trajectory_time_base,
                "gps_week": out.gps_week,
            },
            "truth_classes": {"0": "none", "1": "ground", "2": "stem", "3": "branch", "4": "foliage", "5": "shrub"},
            "terrain": {
                "x0_m": survey.terrain.x0_m,
                "y0_m": survey.terrain.y0_m,
                "cell_m": survey.terrain.cell_m,
                "shape": list(survey.terrain.heights_m.shape),
            },
            "summary": survey.summary,
        },
    )
    return paths
