"""What the correction did to the trajectory and, with a truth, the trajectory's errors before and after."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ...errors import InputFormatError
from ...geometry.pose import Trajectory
from .values import F64, I64, Points2, json_ready

# Time series in report.json are thinned to at most this many samples (the figures plot the same).
MAX_SERIES_SAMPLES = 1000


def wrap_deg(angle_deg: F64) -> F64:
    """Angles to [−180, 180) degrees.

    >>> wrap_deg(np.array([190.0, -181.0, 5.0])).tolist()
    [-170.0, 179.0, 5.0]
    """
    return (np.asarray(angle_deg) + 180.0) % 360.0 - 180.0


def _abs_summary(values: F64) -> dict:
    a = np.abs(values)
    if len(a) == 0:
        return {"mean": None, "rmse": None, "p95": None, "max": None}
    return json_ready(
        {
            "mean": float(a.mean()),
            "rmse": float(np.sqrt(np.mean(a**2))),
            "p95": float(np.percentile(a, 95)),
            "max": float(a.max()),
        }
    )


def thin_index(n: int, max_samples: int = MAX_SERIES_SAMPLES) -> I64:
    """Every k-th of ``n`` samples so at most ``max_samples`` remain, the last one kept."""
    step = max(1, math.ceil(n / max_samples))
    idx = np.arange(0, n, step)
    return idx if n == 0 or idx[-1] == n - 1 else np.append(idx, n - 1)


@dataclass(frozen=True)
class PoseDifferences:
    """Per-pose differences of one trajectory from another (a correction, or an error against truth).

    Attributes
    ----------
    time_s : (n,) sample times, seconds.
    dxyz_m : (n, 3) position differences east, north, up, metres.
    dyaw_deg : (n,) heading differences wrapped to [−180, 180), degrees.
    """

    time_s: F64
    dxyz_m: F64
    dyaw_deg: F64

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def horizontal_m(self) -> F64:
        return np.hypot(self.dxyz_m[:, 0], self.dxyz_m[:, 1])

    @property
    def vertical_m(self) -> F64:
        return self.dxyz_m[:, 2]

    def summary(self, mask: NDArray[np.bool_] | None = None) -> dict:
        """{horizontal_m, vertical_m, heading_deg: {mean, rmse, p95, max} of the absolute values}, poses."""
        m = np.ones(len(self), bool) if mask is None else mask
        return {
            "poses": int(np.count_nonzero(m)),
            "horizontal_m": _abs_summary(self.horizontal_m[m]),
            "vertical_m": _abs_summary(self.vertical_m[m]),
            "heading_deg": _abs_summary(self.dyaw_deg[m]),
        }


def pose_differences(trajectory: Trajectory, reference: Trajectory) -> PoseDifferences:
    """``trajectory − reference`` at the trajectory's samples inside the reference's time span.

    Both must share the local origin and the time base. The reference is interpolated (linear
    position, slerp rotation) at the trajectory's times.

    Raises
    ------
    InputFormatError
        When the two do not overlap in time (another time base, or another survey).
    """
    if not np.allclose(trajectory.origin_m, reference.origin_m):
        raise ValueError("pose_differences needs trajectories around the same local origin")
    t0, t1 = reference.span_s
    inside = (trajectory.time_s >= t0) & (trajectory.time_s <= t1)
    if not np.any(inside):
        a0, a1 = trajectory.span_s
        raise InputFormatError(
            f"the trajectories do not overlap in time: {a0:.3f}–{a1:.3f} s against {t0:.3f}–{t1:.3f} s; "
            "are both in the same time base (GPS week seconds or adjusted standard GPS time)?"
        )
    t = trajectory.time_s[inside]
    xyz_ref, rot_ref = reference.interpolate(t)
    from ...geometry.pose import rpy_deg_from_rotation

    yaw = trajectory.rpy_deg[inside, 2]
    return PoseDifferences(t, trajectory.xyz_m[inside] - xyz_ref, wrap_deg(yaw - rpy_deg_from_rotation(rot_ref)[:, 2]))


def gnss_sigma(trajectory: Trajectory) -> dict[str, F64] | None:
    """The trajectory's own 1-σ: horizontal √(σx² + σy²), vertical σz (m), heading σyaw (deg); None without."""
    if trajectory.sigma_xyz_m is None:
        return None
    s = trajectory.sigma_xyz_m
    out = {"horizontal_m": np.hypot(s[:, 0], s[:, 1]), "vertical_m": s[:, 2].copy()}
    if trajectory.sigma_rpy_deg is not None:
        out["heading_deg"] = trajectory.sigma_rpy_deg[:, 2].copy()
    return out


def inside_stand(xy_m: Points2, stems_xy_m: Points2) -> NDArray[np.bool_]:
    """(n,) True for points inside the convex hull of the stems (their bounding box when the hull is flat).

    The stretch "where stems are in view": poses inside the stand the reference covers.
    """
    xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
    stems = np.asarray(stems_xy_m, dtype=np.float64).reshape(-1, 2)
    if len(stems) == 0:
        return np.zeros(len(xy), bool)
    lo, hi = stems.min(axis=0), stems.max(axis=0)
    box = np.all((xy >= lo) & (xy <= hi), axis=1)
    if len(stems) < 3 or np.any(hi - lo < 1e-6):
        return box
    from scipy.spatial import Delaunay, QhullError

    try:
        return Delaunay(stems).find_simplex(xy) >= 0
    except QhullError:  # collinear stems
        return box


@dataclass(frozen=True)
class TrajectoryAccuracy:
    """What the correction did to the trajectory and, with a truth, how far both are from it.

    Attributes
    ----------
    correction : corrected − input at every input sample.
    sigma : the input's 1-σ per sample (see :func:`gnss_sigma`), or None.
    error_before, error_after : input − truth and corrected − truth at the samples the truth covers;
        None without a truth.
    in_stand : (len(error_before),) True where the true position lies inside the stand; None without truth.
    t0_s : start of the input trajectory; the series in :meth:`to_dict` count seconds from it.
    """

    correction: PoseDifferences
    sigma: dict[str, F64] | None = None
    error_before: PoseDifferences | None = None
    error_after: PoseDifferences | None = None
    in_stand: NDArray[np.bool_] | None = None
    t0_s: float = 0.0

    def to_dict(self) -> dict:
        c = self.correction
        idx = thin_index(len(c))
        series = {
            "time_s": np.round(c.time_s[idx] - self.t0_s, 3),
            "horizontal_m": np.round(c.horizontal_m[idx], 4),
            "vertical_m": np.round(c.vertical_m[idx], 4),
            "heading_deg": np.round(c.dyaw_deg[idx], 5),
        }
        if self.sigma is not None:
            for key, values in self.sigma.items():
                series[f"gnss_sigma_{key}"] = np.round(values[idx], 4)
        out = {
            "correction": {
                **{k: v for k, v in c.summary().items() if k != "poses"},
                "poses": len(c),
                "series": json_ready(series),
            }
        }
        if self.error_before is not None and self.error_after is not None and self.in_stand is not None:
            b, a = self.error_before, self.error_after
            idx = thin_index(len(b))
            out["error"] = {
                "all": {"before": b.summary(), "after": a.summary()},
                "in_stand": {
                    "before": b.summary(self.in_stand),
                    "after": a.summary(self.in_stand),
                    "definition": "poses whose true position lies inside the convex hull of the "
                    "reference stems (else of the detected stems)",
                },
                "series": json_ready(
                    {
                        "time_s": np.round(b.time_s[idx] - self.t0_s, 3),
                        "before_horizontal_m": np.round(b.horizontal_m[idx], 4),
                        "after_horizontal_m": np.round(a.horizontal_m[idx], 4),
                        "before_vertical_m": np.round(b.vertical_m[idx], 4),
                        "after_vertical_m": np.round(a.vertical_m[idx], 4),
                        "before_heading_deg": np.round(b.dyaw_deg[idx], 5),
                        "after_heading_deg": np.round(a.dyaw_deg[idx], 5),
                        "in_stand": self.in_stand[idx].tolist(),
                    }
                ),
            }
        return out


def trajectory_accuracy(
    input_trajectory: Trajectory,
    corrected_trajectory: Trajectory,
    truth: Trajectory | None = None,
    stand_xy_m: Points2 | None = None,
) -> TrajectoryAccuracy:
    """Correction magnitude over time and, with ``truth``, the errors before and after.

    Parameters
    ----------
    input_trajectory, corrected_trajectory : the same samples before and after, one local origin.
    truth : the true trajectory (same origin and time base), or None.
    stand_xy_m : (k, 2) stem positions whose convex hull is "the stand" (see :func:`inside_stand`).
    """
    correction = pose_differences(corrected_trajectory, input_trajectory)
    if len(correction) != len(input_trajectory):
        raise InputFormatError(
            f"the corrected trajectory covers only {len(correction)} of the input's {len(input_trajectory)} "
            "samples: it does not belong to this input trajectory"
        )
    t0 = float(input_trajectory.time_s[0])
    if truth is None:
        return TrajectoryAccuracy(correction, gnss_sigma(input_trajectory), t0_s=t0)
    before = pose_differences(input_trajectory, truth)
    after = pose_differences(corrected_trajectory, truth)
    true_xy, _ = truth.interpolate(before.time_s)
    stand = inside_stand(true_xy[:, :2], np.empty((0, 2)) if stand_xy_m is None else stand_xy_m)
    return TrajectoryAccuracy(correction, gnss_sigma(input_trajectory), before, after, stand, t0)
