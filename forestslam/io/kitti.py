"""KITTI odometry poses: the format evo reads as ``evo_traj kitti`` / ``evo_ape kitti``.

One pose a line, the first three rows of T_world_body = [R | t] row-major, 12 numbers separated by one space
(r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz), no header and no time column: evo's
``read_kitti_poses_file`` takes 12 entries a row, without a trailing space. The times go to a file of their
own, one a line and in the same order, as the KITTI odometry benchmark's ``times.txt``; evo's contrib script
``kitti_poses_and_timestamps_to_trajectory.py`` joins the two into a TUM file.

Translations are local metres (the trajectory's ``origin_m`` removed, as the project computes), so seven
significant digits are not spent on 6 790 000 m; the origin is recorded beside the file (``report.json``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry.pose import Trajectory
from .atomic import atomic_output

ROTATION_DECIMALS = 10  # 1e-10 in a matrix entry: 6e-9° of rotation
TRANSLATION_DECIMALS = 6  # micrometres
TIME_DECIMALS = 6


def kitti_rows(trajectory: Trajectory) -> np.ndarray:
    """(n, 12): [R | t] of every pose, row-major, t in local metres."""
    rotation = trajectory.rotations.as_matrix()  # (n, 3, 3) body -> world
    return np.concatenate([rotation, trajectory.xyz_m[:, :, None]], axis=2).reshape(-1, 12)


def write_kitti(
    path: str | Path, times_path: str | Path, trajectory: Trajectory, *, protect: tuple[str | Path, ...] = ()
) -> tuple[Path, Path]:
    """Write the poses (``path``) and their times (``times_path``, seconds as the trajectory has them), each
    atomically. Returns both paths."""
    rows = kitti_rows(trajectory)
    r, t = f"%.{ROTATION_DECIMALS}f", f"%.{TRANSLATION_DECIMALS}f"
    row_format = " ".join([r, r, r, t] * 3) + "\n"
    path, times_path = Path(path), Path(times_path)
    with atomic_output(path, protect=protect) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="\n") as f:
            f.writelines(row_format % tuple(row) for row in rows.tolist())
    with atomic_output(times_path, protect=protect) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="\n") as f:
            f.writelines(f"%.{TIME_DECIMALS}f\n" % t_s for t_s in trajectory.time_s.tolist())
    return path, times_path
