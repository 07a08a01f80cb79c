"""The reference stems of a re-simulated survey: what forestslam's front-end finds in the true points."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ...config import Config

F64 = NDArray[np.float64]
Points3 = NDArray[np.float64]  # (n, 3) metres


def reference_stems(true_xyz_m: Points3, origin_m: F64, config: Config | None = None) -> dict[str, np.ndarray]:
    """The stems forestslam's own front-end finds in the true points: the best truth a cloud without a
    tree list has. Its errors (missed, merged or mis-fitted stems) are in the reference too, so a stem
    error measured against it is the correction's error plus the front-end's disagreement with itself
    between a sharp cloud and a corrected one, not an absolute accuracy.

    Returns columns ``id, x, y, z, dbh, arc_fraction, rmse`` (local metres around ``origin_m``).
    """
    from ...frontend.run import run_frontend_points

    stems = run_frontend_points(true_xyz_m, None, config, origin_m=origin_m, observe=False).stems
    return {
        "id": np.array([f"R{i:04d}" for i in stems.id]),
        "x": np.asarray(stems.x_m),
        "y": np.asarray(stems.y_m),
        "z": np.asarray(stems.z_m),
        "dbh": np.asarray(stems.dbh_m),
        "arc_fraction": np.asarray(stems.arc_fraction),
        "rmse": np.asarray(stems.rmse_m),
    }


def empty_reference() -> dict[str, np.ndarray]:
    """The reference of a survey re-simulated without one: the columns, no stem."""
    return {"id": np.array([], dtype="<U5"), **{k: np.zeros(0) for k in ("x", "y", "z", "dbh", "arc_fraction", "rmse")}}
