"""Move every point to where the corrected trajectory puts it: p' = T'(t) · T(t)⁻¹ · p."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from .errors import InputFormatError
from .geometry.pose import CorrectionField, Points3, Times, Trajectory
from .io.las_read import PointBlock
from .io.las_write import rewrite_xyz
from .io.timebase import count_outside


def reproject_block(xyz_m: Points3, gps_time_s: Times, correction: CorrectionField) -> tuple[Points3, int]:
    """Reproject points at their times; points outside the trajectory span stay where they are.

    Returns the new points and how many were left unchanged.
    """
    span_s = (float(correction.time_s[0]), float(correction.time_s[-1]))
    return correction.apply(xyz_m, gps_time_s), count_outside(gps_time_s, span_s)


def reproject_cloud(
    src_path: str | Path,
    dst_path: str | Path,
    source: Trajectory,
    target: Trajectory,
    *,
    chunk_points: int = 2_000_000,
    progress: Callable[[int], None] | None = None,
) -> dict[str, int]:
    """Stream a LAS/LAZ through :func:`reproject_block`; the output differs from the input only in x, y, z.

    Both trajectories must already be in the cloud's time base (read with ``io.time_offset_s``) and
    around the same local origin. Returns point counts.
    """
    left = 0
    correction = CorrectionField.between(source, target)

    def new_xyz(block: PointBlock) -> Points3:
        nonlocal left
        if block.gps_time_s is None:
            raise InputFormatError(
                f"{src_path} has no gps_time (its LAS point format stores none): its points "
                "cannot be placed on the trajectory"
            )
        xyz, n_out = reproject_block(block.xyz_m, block.gps_time_s, correction)
        left += n_out
        return xyz

    n = rewrite_xyz(src_path, dst_path, new_xyz, origin_m=source.origin_m, chunk_points=chunk_points, progress=progress)
    return {"points": n, "points_outside_trajectory": left}
