"""The files of a correction run, each written completely or not at all (through forestslam.io)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable

from .config import config_to_toml
from .geometry.pose import Trajectory
from .io.atomic import write_text
from .io.jsonio import write_json
from .io.npz import write_npz
from .io.stems_table import write_stem_table
from .io.trajectory import write_trajectory
from .reproject import reproject_cloud

OUTPUT_FILES = (
    "corrected.laz",
    "trajectory_corrected.csv",
    "trajectory_corrected.tum",
    "stems.csv",
    "stems_input.csv",
    "report_data.npz",
    "report.json",
    "config.toml",
)


def _inputs_record(survey_path: Path, trajectory_path: Path) -> dict:
    """What ``forestslam report`` needs to find the inputs again: paths (as given and absolute), extent, CRS."""
    from .io.geojson import epsg_from_wkt
    from .io.las_header import read_las_info

    info = read_las_info(survey_path)
    return {
        "survey": str(survey_path),
        "trajectory": str(trajectory_path),
        "survey_absolute": str(Path(survey_path).resolve()),
        "trajectory_absolute": str(Path(trajectory_path).resolve()),
        "survey_extent_m": {"min": info.mins, "max": info.maxs},
        "epsg": epsg_from_wkt(info.crs_wkt),
    }


def write_corrected_cloud(
    survey_path: str | Path,
    out_dir: Path,
    source: Trajectory,
    target: Trajectory,
    chunk_points: int,
    progress: Callable[[str, float, float], None] | None = None,
    total_points: int = 0,
) -> dict:
    """``corrected.laz``: the survey streamed through p' = T'(t)·T(t)⁻¹·p; returns the reprojection record.

    Written in blocks of :func:`~forestslam.io.las_read.pass_block_points`, so the progress moves 16 times a
    pass or more; ``total_points`` is the survey's point count.
    """
    from .io.las_read import pass_block_points

    def on_chunk(done: int) -> None:
        if progress is not None:
            progress("reproject", done, total_points)

    on_chunk(0)
    block = pass_block_points(total_points, chunk_points) if total_points > 0 else chunk_points
    return reproject_cloud(
        survey_path, out_dir / "corrected.laz", source, target, chunk_points=block, progress=on_chunk
    )


def write_correction_outputs(result, survey_path: str | Path, trajectory_path: str | Path, out_dir: Path, double_stems):
    """Every output of :func:`forestslam.pipeline.correct` but the cloud (:func:`write_corrected_cloud`,
    recorded in ``result.reprojection``); the report goes last. ``double_stems`` is the
    :class:`~forestslam.frontend.passes.ReportData` measured on the refitted stems.

    Besides the trajectory, stems and config: ``stems_input.csv`` (the stems of the uncorrected
    cloud) and ``report_data.npz`` (double stems' slice points before and after, a few hundred kB), so
    ``forestslam report`` can measure the run against a reference from this folder and the inputs alone.
    """
    inputs = (Path(survey_path), Path(trajectory_path))
    paths = {name: out_dir / name for name in OUTPUT_FILES}
    # The corrected trajectory keeps the input's timestamps (undo the configured time offset).
    c = result.corrected_trajectory
    offset = result.config.io.time_offset_s
    out_traj = Trajectory(c.time_s - offset, c.xyz_m, c.quat_xyzw, c.origin_m)
    write_trajectory(paths["trajectory_corrected.csv"], out_traj, include_sigmas=False, protect=inputs)
    # The same poses as TUM, for trajectory tools: evo_ape tum truth.tum trajectory_corrected.tum
    write_trajectory(paths["trajectory_corrected.tum"], out_traj, fmt="tum", protect=inputs)
    write_stem_table(paths["stems.csv"], result.stems.columns(), origin_m=result.stems.origin_m, protect=inputs)
    fe = result.frontend
    write_stem_table(paths["stems_input.csv"], fe.stems.columns(), origin_m=fe.stems.origin_m, protect=inputs)
    # Double stems before and after: the slice points are gone once this run ends, so keep a few.
    write_npz(paths["report_data.npz"], double_stems.to_arrays(), protect=inputs)
    write_text(paths["config.toml"], config_to_toml(result.config), protect=inputs)
    result = dataclasses.replace(result, outputs={k: str(v) for k, v in paths.items()})
    write_json(paths["report.json"], {**result.report(), "inputs": _inputs_record(*inputs)})
    return result
