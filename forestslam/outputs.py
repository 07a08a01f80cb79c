"""The files of a correction run, each written completely or not at all (through forestslam.io)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable


from .config import config_to_toml
from .io.atomic import write_text
from .io.jsonio import write_json
from .io.stems_table import write_stem_table
from .io.trajectory import write_trajectory
from .pose import Trajectory
from .reproject import reproject_cloud

OUTPUT_FILES = ("corrected.laz", "trajectory_corrected.csv", "stems.csv", "report.json", "config.toml")


def write_correction_outputs(result, survey_path: str | Path, trajectory_path: str | Path, out_dir: Path,
                             progress: Callable[[str, float, float], None] | None = None):
    """Write every output of :func:`forestslam.correction.correct`; the report goes last."""
    inputs = (Path(survey_path), Path(trajectory_path))
    paths = {name: out_dir / name for name in OUTPUT_FILES}
    total = result.frontend.points

    def on_chunk(done: int) -> None:
        if progress is not None:
            progress("reproject", done, total)

    reprojection = reproject_cloud(survey_path, paths["corrected.laz"], result.input_trajectory,
                                   result.corrected_trajectory, chunk_points=result.config.io.chunk_points,
                                   progress=on_chunk)
    # The corrected trajectory keeps the input's timestamps (undo the configured time offset).
    c = result.corrected_trajectory
    offset = result.config.io.time_offset_s
    out_traj = Trajectory(c.time_s - offset, c.xyz_m, c.quat_xyzw, c.origin_m)
    write_trajectory(paths["trajectory_corrected.csv"], out_traj, include_sigmas=False, protect=inputs)
    write_stem_table(paths["stems.csv"], result.stems.columns(), origin_m=result.stems.origin_m, protect=inputs)
    write_text(paths["config.toml"], config_to_toml(result.config), protect=inputs)
    result = dataclasses.replace(result, reprojection=reprojection,
                                 outputs={k: str(v) for k, v in paths.items()})
    write_json(paths["report.json"], result.report())
    return result
