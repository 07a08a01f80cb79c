"""What the accuracy report measures against: the matching gate, the detection limit, the DBH classes."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...errors import ConfigError
from .values import F64, Points2


@dataclass(frozen=True)
class ReportParams:
    """What the accuracy report measures against, with units in the names.

    Attributes
    ----------
    gate_m : largest horizontal distance of a detected–reference pair, metres.
    detection_limit_m : reference stems thinner than this DBH are left out of completeness, metres.
    dbh_class_edges_m : lower edges of the DBH classes, metres, increasing; the last class is open
        (default 10–20, 20–30, 30–40, ≥ 40 cm).
    arrow_scale : the stem-map arrows show position errors this many times longer than they are;
        None picks 1, 2, 5, 10, … so the median error spans about half the stem spacing.
    reference_margin_m : a reference stem farther than this outside the cloud's extent is an error.
    """

    gate_m: float = 0.5
    detection_limit_m: float = 0.10
    dbh_class_edges_m: tuple[float, ...] = (0.10, 0.20, 0.30, 0.40)
    arrow_scale: float | None = None
    reference_margin_m: float = 10.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "dbh_class_edges_m", tuple(float(e) for e in self.dbh_class_edges_m))
        # (name, value, smallest, largest, smallest allowed itself)
        checks = [
            ("gate_m", self.gate_m, 0.0, 10.0, False),
            ("detection_limit_m", self.detection_limit_m, 0.0, 3.0, True),
            *([("arrow_scale", self.arrow_scale, 0.0, 1000.0, False)] if self.arrow_scale is not None else []),
            ("reference_margin_m", self.reference_margin_m, 0.0, 10_000.0, True),
        ]
        for name, value, lo, hi, lo_ok in checks:
            ok = (
                isinstance(value, (int, float))
                and math.isfinite(value)
                and value <= hi
                and (value > lo or (lo_ok and value == lo))
            )
            if not ok:
                interval = f"{'[' if lo_ok else '('}{lo:g}, {hi:g}]"
                raise ConfigError(f"report parameter {name} = {value!r} is outside {interval}")
        edges = np.asarray(self.dbh_class_edges_m)
        if len(edges) == 0 or not np.all(np.isfinite(edges)) or np.any(edges < 0) or np.any(np.diff(edges) <= 0):
            raise ConfigError(
                f"report parameter dbh_class_edges_m = {list(self.dbh_class_edges_m)} must be "
                "one or more increasing diameters ≥ 0 m, e.g. 0.1, 0.2, 0.3, 0.4"
            )

    def class_labels(self) -> list[str]:
        """'10–20 cm', …, '≥40 cm'."""
        cm = [f"{100 * e:g}" for e in self.dbh_class_edges_m]
        return [f"{a}–{b} cm" for a, b in zip(cm[:-1], cm[1:])] + [f"≥{cm[-1]} cm"]


def auto_arrow_scale(errors_m: F64, stems_xy_m: Points2) -> float:
    """Exaggeration for the stem map: 1, 2, 5, 10, … so the median error spans ~½ the stem spacing.

    >>> auto_arrow_scale(np.array([0.2, 0.3]), np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]]))
    10.0
    """
    from scipy.spatial import cKDTree

    e = np.asarray(errors_m, dtype=np.float64)
    e = e[np.isfinite(e) & (e > 0)]
    xy = np.asarray(stems_xy_m, dtype=np.float64).reshape(-1, 2)
    if len(e) == 0 or len(xy) < 2:
        return 1.0
    spacing = float(np.median(cKDTree(xy).query(xy, k=2)[0][:, 1]))
    wanted = max(1.0, spacing / 2.0 / float(np.median(e)))
    steps = np.array([m * 10.0**p for p in range(4) for m in (1, 2, 5)])
    return float(steps[np.argmin(np.abs(np.log(steps / wanted)))])  # the nearest step, in ratio
