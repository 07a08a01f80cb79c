"""Quality flags of stems and observations: the bits of ``quality`` in stems.csv and the tests that set
them (0: nothing to remark)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..config import StemConfig
from ..geometry.circles import CircleFit, fit_circle
from ..geometry.clusters import split_by_time_gaps

__all__ = [
    "FEW_POINTS",
    "FROM_COLUMN",
    "HIGH_RMSE",
    "PARTIAL_ARC",
    "PASSES_DISAGREE",
    "QUALITY_FLAGS",
    "RADIUS_PRIOR",
    "passes_disagree",
    "quality_flags",
    "quality_names",
]

PARTIAL_ARC = 1  # under half of the circle seen
HIGH_RMSE = 2  # residual above half the allowed maximum
PASSES_DISAGREE = 4  # time-separated passes give centres apart: a double stem (trajectory error)
FEW_POINTS = 8  # fewer than twice the minimum of points
RADIUS_PRIOR = 16  # observations: arc too short to fit a radius; it comes from a nearby observation
FROM_COLUMN = 32  # stems: fitted on the 1.0–4.0 m column (leaning, tapering), not on the breast-height slice
QUALITY_FLAGS = {
    PARTIAL_ARC: "partial_arc",
    HIGH_RMSE: "high_rmse",
    PASSES_DISAGREE: "passes_disagree",
    FEW_POINTS: "few_points",
    RADIUS_PRIOR: "radius_prior",
    FROM_COLUMN: "from_column",
}


def quality_names(quality) -> NDArray[np.str_]:
    """(n,) the flags of each ``quality`` bit mask by name, comma-separated ("" when none): what the
    GeoJSON carries beside the number.

    >>> quality_names(np.array([0, PARTIAL_ARC | FEW_POINTS])).tolist()
    ['', 'partial_arc,few_points']
    """
    q = np.asarray(quality, dtype=np.int64)
    return np.array([",".join(name for bit, name in QUALITY_FLAGS.items() if v & bit) for v in q.tolist()], dtype=str)


_DISAGREE_M = 0.05  # passes whose centres lie farther apart than this (and 3 RMSE) disagree


def quality_flags(arc_fraction, rmse_m, n_inliers, max_rmse_m: float, min_points: int) -> NDArray[np.uint8]:
    """``PARTIAL_ARC``, ``HIGH_RMSE`` and ``FEW_POINTS`` of circles (scalars or arrays alike) that passed
    tests allowing ``max_rmse_m`` and needing ``min_points`` inliers.

    >>> quality_flags(np.array([0.8, 0.4]), np.array([0.003, 0.012]), np.array([300, 30]), 0.02, 20).tolist()
    [0, 11]
    """
    arc, rmse, n = np.asarray(arc_fraction), np.asarray(rmse_m), np.asarray(n_inliers)
    return (
        np.where(arc < 0.5, PARTIAL_ARC, 0)
        | np.where(rmse > 0.5 * max_rmse_m, HIGH_RMSE, 0)
        | np.where(n < 2 * min_points, FEW_POINTS, 0)
    ).astype(np.uint8)


def passes_disagree(
    xy: NDArray[np.float64],
    times: NDArray[np.float64],
    fit: CircleFit,
    cfg: StemConfig,
    rng: np.random.Generator,
    gap_s: float,
) -> bool:
    """Whether passes (point runs split at time gaps) of one stem give circles apart from each other
    (``PASSES_DISAGREE``)."""
    runs = split_by_time_gaps(times, gap_s, stable=False)
    if len(runs) < 2:
        return False
    centres = []
    for part in runs:
        if len(part) < cfg.min_points:
            continue
        f = fit_circle(
            xy[part],
            threshold_m=fit.threshold_m,
            iterations=cfg.ransac_iterations // 2,
            radius_range_m=(fit.radius_m * 0.7, fit.radius_m * 1.3),
            bin_deg=cfg.arc_bin_deg,
            adaptive_threshold=False,
            rng=rng,
        )
        if f is not None and f.inside_fraction <= cfg.max_inside_fraction and f.n_inliers >= cfg.min_points:
            centres.append(f.centre_xy_m)
    if len(centres) < 2:
        return False
    c = np.asarray(centres)
    spread = np.max(np.hypot(*(c[:, None, :] - c[None, :, :]).transpose(2, 0, 1)))
    return bool(spread > max(_DISAGREE_M, 3 * fit.rmse_m))
