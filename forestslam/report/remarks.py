"""The report's remarks in plain words: what its numbers leave out, and what the correction made worse."""

from __future__ import annotations

import numpy as np

from ..geometry.pose import Trajectory
from ..io.stems_table import StemTable
from .folder import RunFolder
from .metrics import ReportParams, StemSetAccuracy, TrajectoryAccuracy


def missing_file_remarks(run: RunFolder) -> list[str]:
    """One remark per optional file the run folder lacks."""
    return [
        f"{name} is missing from {run.path} (written by an older forestslam?): the figures and "
        "numbers that need it are left out; rerun forestslam correct to get them."
        for name in run.missing
    ]


def stem_remarks(
    before: StemSetAccuracy | None, after: StemSetAccuracy, reference: StemTable, params: ReportParams
) -> list[str]:
    """Reference stems below the detection limit, stem positions made worse, a reference that matches nothing."""
    out = []
    small = int(np.count_nonzero(reference.dbh_m < params.detection_limit_m))
    if small:
        they = "it is" if small == 1 else "they are"
        out.append(
            f"{small} of the {len(reference)} reference stems {'is' if small == 1 else 'are'} thinner than "
            f"the detection limit ({100 * params.detection_limit_m:g} cm DBH): {they} left out of completeness, "
            "and a stem matched to one is not counted as a commission error."
        )
    if before is not None:
        b, a = before.overall.position.rmse_m, after.overall.position.rmse_m
        if np.isfinite(a) and np.isfinite(b) and a > b:
            out.append(
                f"Stem positions got worse with the correction: RMSE {100 * b:.1f} cm before, "
                f"{100 * a:.1f} cm after. Check the correction before using the corrected cloud."
            )
    if len(after.match) == 0:
        out.append(
            f"No detected stem lies within {100 * params.gate_m:g} cm of a reference stem: are the reference "
            "and the cloud in the same coordinate system?"
        )
    return out


def control_remarks(control: dict | None, reference: StemTable) -> list[str]:
    """A reference that holds the run's tied control stems measures them against their own survey."""
    if not control or not control.get("tied"):
        return []
    tied = {k for k, v in (control.get("status") or {}).items() if v == "tied"}
    shared = sorted(tied & {str(i) for i in reference.id})
    if not shared:
        return []
    return [
        f"{len(shared)} reference stem(s) ({', '.join(shared[:5])}{', ...' if len(shared) > 5 else ''}) were "
        "control stems tied in the correction: their errors are not an independent check; keep control "
        "stems out of the reference"
    ]


def trajectory_remarks(run: RunFolder, traj: TrajectoryAccuracy, truth: Trajectory | None) -> list[str]:
    """What the trajectory numbers lack, and every error the correction made larger in the stand."""
    out = []
    if run.input_trajectory.sigma_xyz_m is None:
        out.append(
            f"{run.input_trajectory_path.name} has no 1-σ columns (sx, sy, sz, …): the correction "
            "cannot be compared with the trajectory's own uncertainty."
        )
    if truth is None:
        return out + [
            "No truth trajectory was given: the trajectory's errors are not measured, only how much "
            "the correction moved it."
        ]
    if traj.error_before is not None and len(traj.error_before) < len(run.input_trajectory):
        out.append(
            f"The truth trajectory covers {len(traj.error_before)} of the {len(run.input_trajectory)} "
            "poses; the errors are measured on those."
        )
    stand = traj.to_dict()["error"]["in_stand"]
    for key, name, scale, fmt, unit in (
        ("horizontal_m", "horizontal", 100, ".1f", "cm"),
        ("vertical_m", "vertical", 100, ".1f", "cm"),
        ("heading_deg", "heading", 1, ".3f", "deg"),
    ):
        b, a = stand["before"][key]["rmse"], stand["after"][key]["rmse"]
        if b is not None and a is not None and a > 1.05 * b:
            out.append(
                f"The {name} trajectory error in the stand got larger with the correction: RMSE "
                f"{scale * b:{fmt}} {unit} before, {scale * a:{fmt}} {unit} after."
            )
    return out
