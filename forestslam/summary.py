"""What a survey and its trajectory hold, checked against each other before any long work starts."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .config import Config
from .io.las_header import read_las_info, require_gps_time
from .io.las_read import iter_point_chunks
from .io.timebase import check_time_overlap, count_outside
from .io.trajectory import read_trajectory, trajectory_summary


def survey_summary(survey_path: str | Path, trajectory_path: str | Path, config: Config) -> dict[str, Any]:
    """Read the cloud's header and times and the trajectory; check their time bases overlap.

    Returns a JSON-ready dict, with ``text``: the lines the CLI prints.
    """
    info = read_las_info(survey_path)
    require_gps_time(info)
    origin = info.default_origin()
    traj = read_trajectory(trajectory_path, origin_m=origin, time_offset_s=config.io.time_offset_s)
    t_min, t_max, n_outside = np.inf, -np.inf, 0
    for block in iter_point_chunks(survey_path, config.io.chunk_points, origin_m=origin):  # one streamed pass
        t = block.gps_time_s
        assert t is not None  # require_gps_time above: the point format stores gps_time
        t_min = min(t_min, float(t.min()))
        t_max = max(t_max, float(t.max()))
        n_outside += count_outside(t, traj.span_s)
    overlap = check_time_overlap((t_min, t_max), traj.span_s, cloud_time_type=info.gps_time_type,
                                 cloud_name=info.path.name, trajectory_name=Path(trajectory_path).name)
    tsum = trajectory_summary(traj)
    extent = info.maxs - info.mins
    text = [
        f"{info.path.name}: {info.point_count:,} points, LAS {info.version} point format {info.point_format_id}, "
        f"{info.gps_time_type.replace('_', ' ')} GPS time",
        f"  extent {extent[0]:.1f} x {extent[1]:.1f} x {extent[2]:.1f} m around "
        f"({info.mins[0]:.1f}, {info.mins[1]:.1f}, {info.mins[2]:.1f}); "
        f"CRS {'WKT present' if info.crs_wkt else 'not stated'}",
        f"  point times {t_min:.3f} - {t_max:.3f} s ({t_max - t_min:.1f} s)",
        f"{Path(trajectory_path).name}: {len(traj):,} poses at {traj.rate_hz:.1f} Hz over "
        f"{traj.span_s[1] - traj.span_s[0]:.1f} s, path {tsum.get('path_length_m', float('nan')):.1f} m"
        + (", with 1-sigma columns" if traj.sigma_xyz_m is not None else ", no 1-sigma columns"),
        f"  time overlap covers {100 * overlap.cloud_fraction_covered:.1f} % of the cloud; "
        f"{n_outside:,} points lie outside the trajectory span",
    ]
    return {
        "survey": {"path": str(info.path), "points": info.point_count, "version": info.version,
                   "point_format": info.point_format_id, "gps_time_type": info.gps_time_type,
                   "mins_m": info.mins, "maxs_m": info.maxs, "time_span_s": [t_min, t_max],
                   "has_crs": info.crs_wkt is not None},
        "trajectory": {"path": str(trajectory_path), **tsum},
        "overlap": {"cloud_fraction_covered": overlap.cloud_fraction_covered, "points_outside": n_outside},
        "text": text,
    }
