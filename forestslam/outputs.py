"""The files of a correction run, each written completely or not at all (through forestslam.io)."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .config import config_to_toml
from .errors import ConfigError
from .geometry.pose import Trajectory
from .io.atomic import write_text
from .io.jsonio import write_json
from .io.kitti import write_kitti
from .io.npz import write_npz
from .io.sbet import SbetRecords, write_sbet
from .io.sbet_trajectory import GeodeticFrame, corrected_sbet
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
# The corrected trajectory's formats (--trajectory-format) and their files: csv and tum are always written
# (OUTPUT_FILES); kitti and sbet on request, sbet also whenever the input trajectory was an SBET.
TRAJECTORY_FORMATS = ("csv", "tum", "kitti", "sbet")
TRAJECTORY_FORMAT_FILES = {
    "csv": ("trajectory_corrected.csv",),
    "tum": ("trajectory_corrected.tum",),
    "kitti": ("trajectory_corrected_kitti.txt", "trajectory_corrected_kitti_times.txt"),
    "sbet": ("trajectory_corrected_sbet.out",),
}


def trajectory_formats(asked: str | Iterable[str] | None) -> tuple[str, ...]:
    """The formats asked for (one name, several, or None), checked: ConfigError names an unknown one."""
    names = () if asked is None else (asked,) if isinstance(asked, str) else tuple(asked)
    for name in names:
        if name not in TRAJECTORY_FORMATS:
            raise ConfigError(
                f"unknown trajectory format {name!r} (--trajectory-format): choose among "
                f"{', '.join(TRAJECTORY_FORMATS)}"
            )
    return tuple(dict.fromkeys(names))


@dataclass(frozen=True, eq=False)
class TrajectoryExport:
    """Which formats the corrected trajectory is written in beyond csv and tum, and for an SBET the frame
    (CRS, geoid height) and the input SBET's records, whose other fields it keeps (None: not an SBET input)."""

    formats: tuple[str, ...] = ()
    sbet_frame: GeodeticFrame | None = None
    sbet_template: SbetRecords | None = None

    def files(self) -> tuple[str, ...]:
        """The file names these formats add to OUTPUT_FILES."""
        return tuple(f for name in self.formats if name in ("kitti", "sbet") for f in TRAJECTORY_FORMAT_FILES[name])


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


def write_correction_outputs(
    result,
    survey_path: str | Path,
    trajectory_path: str | Path,
    out_dir: Path,
    double_stems,
    export: TrajectoryExport | None = None,
):
    """Every output of :func:`forestslam.pipeline.correct` but the cloud (:func:`write_corrected_cloud`,
    recorded in ``result.reprojection``); the report goes last. ``double_stems`` is the
    :class:`~forestslam.frontend.passes.ReportData` measured on the refitted stems.

    Besides the trajectory, stems and config: ``stems_input.csv`` (the stems of the uncorrected
    cloud) and ``report_data.npz`` (double stems' slice points before and after, a few hundred kB), so
    ``forestslam report`` can measure the run against a reference from this folder and the inputs alone.
    ``export`` adds the trajectory's KITTI and SBET files (:class:`TrajectoryExport`).
    """
    inputs = (Path(survey_path), Path(trajectory_path))
    export = export or TrajectoryExport()
    paths = {name: out_dir / name for name in (*OUTPUT_FILES, *export.files())}
    # The corrected trajectory keeps the input's timestamps (undo the configured time offset).
    c = result.corrected_trajectory
    offset = result.config.io.time_offset_s
    out_traj = Trajectory(c.time_s - offset, c.xyz_m, c.quat_xyzw, c.origin_m)
    write_trajectory(paths["trajectory_corrected.csv"], out_traj, include_sigmas=False, protect=inputs)
    # The same poses as TUM, for trajectory tools: evo_ape tum truth.tum trajectory_corrected.tum
    write_trajectory(paths["trajectory_corrected.tum"], out_traj, fmt="tum", protect=inputs)
    _write_trajectory_formats(paths, out_traj, export, inputs)
    write_stem_table(paths["stems.csv"], result.stems.columns(), origin_m=result.stems.origin_m, protect=inputs)
    fe = result.frontend
    write_stem_table(paths["stems_input.csv"], fe.stems.columns(), origin_m=fe.stems.origin_m, protect=inputs)
    # Double stems before and after: the slice points are gone once this run ends, so keep a few.
    write_npz(paths["report_data.npz"], double_stems.to_arrays(), protect=inputs)
    write_text(paths["config.toml"], config_to_toml(result.config), protect=inputs)
    result = dataclasses.replace(result, outputs={k: str(v) for k, v in paths.items()})
    write_json(paths["report.json"], {**result.report(), "inputs": _inputs_record(*inputs)})
    return result


def _write_trajectory_formats(
    paths: dict[str, Path], trajectory: Trajectory, export: TrajectoryExport, inputs: tuple[Path, ...]
) -> None:
    """The KITTI pair (poses in the local frame, times beside) and the SBET (the input's layout and its other
    fields, position, attitude and velocities corrected) of ``trajectory``, as ``export`` asks."""
    if "kitti" in export.formats:
        kitti, times = TRAJECTORY_FORMAT_FILES["kitti"]
        write_kitti(paths[kitti], paths[times], trajectory, protect=inputs)
    if "sbet" in export.formats:
        assert export.sbet_frame is not None  # the pipeline resolves the frame before the long stages
        records = corrected_sbet(trajectory, export.sbet_frame, export.sbet_template)
        write_sbet(paths["trajectory_corrected_sbet.out"], records, protect=inputs)
