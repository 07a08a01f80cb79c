"""Accuracy of a stem map and a trajectory: detected stems against reference stems, poses against truth.

Stem detection follows the usual terms of TLS/MLS benchmarks (Liang et al. 2018, ISPRS J. 144:137–179):

* detected stems are matched one-to-one to reference stems within a horizontal gate, minimising the
  summed distance (Hungarian assignment) among the matchings with the most pairs;
* completeness = matched reference stems / reference stems (only those with DBH at or above the
  detection limit; thinner ones may still be matched, and then do not count as commission errors);
* correctness = matched detected stems / detected stems, commission = 1 − correctness;
* position error of a pair = detected − reference centre at 1.3 m (dx east, dy north); DBH error =
  detected − reference DBH. Relative DBH RMSE and bias are in % of the mean reference DBH of the pairs.

Everything here works on plain arrays in local metres; nothing opens a file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..errors import ConfigError, InputFormatError
from ..geometry.pose import Trajectory

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
Points2 = NDArray[np.float64]  # (n, 2) metres

# Time series in report.json are thinned to at most this many samples (the figures plot the same).
MAX_SERIES_SAMPLES = 1000


def _clean(value):
    """JSON-ready: numpy scalars to Python, NaN and infinities to None, floats to 6 decimals."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return [_clean(v) for v in value.tolist()]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return round(value, 6) if math.isfinite(value) else None
    return value


# --- parameters ------------------------------------------------------------------------------------------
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


# --- matching ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class StemMatch:
    """One-to-one pairs of detected and reference stems.

    Attributes
    ----------
    detected : (m,) rows of the detected stems, ascending.
    reference : (m,) rows of their reference stems.
    distance_m : (m,) horizontal distance of each pair, metres, all below the gate.
    """

    detected: I64
    reference: I64
    distance_m: F64

    def __len__(self) -> int:
        return int(self.detected.shape[0])

    def reference_of_detected(self, n_detected: int) -> I64:
        """(n_detected,) the matched reference row of each detected stem, −1 when unmatched."""
        out = np.full(n_detected, -1, np.int64)
        out[self.detected] = self.reference
        return out


def match_stems(detected_xy_m: Points2, reference_xy_m: Points2, gate_m: float = 0.5) -> StemMatch:
    """Match detected stems to reference stems one-to-one within ``gate_m``.

    Among the matchings with the most pairs inside the gate, the one with the least summed distance
    (Hungarian assignment, ``scipy.optimize.linear_sum_assignment``), solved per group of stems that
    gate one another, so thousands of stems need no dense distance matrix.

    Parameters
    ----------
    detected_xy_m : (n, 2) detected stem centres, metres.
    reference_xy_m : (k, 2) reference stem centres, same frame.
    gate_m : largest distance of a pair, metres (pairs at exactly the gate are refused).

    Returns
    -------
    StemMatch

    >>> m = match_stems(np.array([[0.0, 0.0], [0.3, 0.0]]), np.array([[0.25, 0.0], [5.0, 5.0]]))
    >>> m.detected.tolist(), m.reference.tolist(), m.distance_m.round(2).tolist()
    ([1], [0], [0.05])
    """
    from scipy.optimize import linear_sum_assignment
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    det = np.asarray(detected_xy_m, dtype=np.float64).reshape(-1, 2)
    ref = np.asarray(reference_xy_m, dtype=np.float64).reshape(-1, 2)
    empty = StemMatch(np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0))
    if len(det) == 0 or len(ref) == 0:
        return empty
    pairs = cKDTree(det).sparse_distance_matrix(cKDTree(ref), gate_m, output_type="ndarray")
    pairs = pairs[pairs["v"] < gate_m]
    if len(pairs) == 0:
        return empty
    n = len(det)
    # Stems that can pair only within their group are matched group by group (exactly the same optimum).
    graph = coo_matrix((np.ones(len(pairs)), (pairs["i"], n + pairs["j"])), shape=(n + len(ref),) * 2)
    _, group = connected_components(graph, directed=False)
    out_d, out_r, out_dist = [], [], []
    pair_group = group[pairs["i"]]
    order = np.argsort(pair_group, kind="stable")
    for chunk in np.split(order, np.flatnonzero(np.diff(pair_group[order])) + 1):
        i, j, d = pairs["i"][chunk], pairs["j"][chunk], pairs["v"][chunk]
        rows, cols = np.unique(i), np.unique(j)
        # Out-of-gate pairs cost more than any matching's whole distance: the most pairs win first.
        refuse = gate_m * (min(len(rows), len(cols)) + 1)
        cost = np.full((len(rows), len(cols)), refuse)
        cost[np.searchsorted(rows, i), np.searchsorted(cols, j)] = d
        r, c = linear_sum_assignment(cost)
        ok = cost[r, c] < gate_m
        out_d.append(rows[r[ok]])
        out_r.append(cols[c[ok]])
        out_dist.append(cost[r[ok], c[ok]])
    d_rows, r_rows, dist = np.concatenate(out_d), np.concatenate(out_r), np.concatenate(out_dist)
    order = np.argsort(d_rows)
    return StemMatch(d_rows[order].astype(np.int64), r_rows[order].astype(np.int64), dist[order])


# --- stem accuracy -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PositionErrors:
    """Horizontal position errors of matched pairs (detected − reference), metres."""

    n: int
    mean_m: float
    rmse_m: float
    bias_dx_m: float
    bias_dy_m: float
    max_m: float

    @staticmethod
    def of(dx_m: F64, dy_m: F64) -> "PositionErrors":
        if len(dx_m) == 0:
            return PositionErrors(0, *(math.nan,) * 5)
        e = np.hypot(dx_m, dy_m)
        return PositionErrors(
            len(e),
            float(e.mean()),
            float(np.sqrt(np.mean(e**2))),
            float(dx_m.mean()),
            float(dy_m.mean()),
            float(e.max()),
        )


@dataclass(frozen=True)
class DbhErrors:
    """DBH errors of matched pairs (detected − reference): metres and % of the mean reference DBH."""

    n: int
    rmse_m: float
    bias_m: float
    rmse_pct: float
    bias_pct: float

    @staticmethod
    def of(detected_dbh_m: F64, reference_dbh_m: F64) -> "DbhErrors":
        if len(detected_dbh_m) == 0:
            return DbhErrors(0, *(math.nan,) * 4)
        e = detected_dbh_m - reference_dbh_m
        rmse, bias, mean_ref = float(np.sqrt(np.mean(e**2))), float(e.mean()), float(reference_dbh_m.mean())
        return DbhErrors(len(e), rmse, bias, 100 * rmse / mean_ref, 100 * bias / mean_ref)


@dataclass(frozen=True)
class DetectionAccuracy:
    """How well one set of detected stems reproduces the reference (overall or in one DBH class).

    Attributes
    ----------
    label : 'all' or the DBH class ('10–20 cm').
    reference : reference stems counted for completeness (DBH ≥ the detection limit, in the class).
    matched_reference : of them, matched.
    detected : detected stems (in the class by their own DBH).
    matched_detected : of them, matched (to any reference stem, also one below the detection limit).
    completeness, correctness, commission : fractions 0–1 (NaN when the count below is 0).
    position : errors of the pairs (pairs in the class by reference DBH).
    dbh : DBH errors of the same pairs.
    """

    label: str
    reference: int
    matched_reference: int
    detected: int
    matched_detected: int
    completeness: float
    correctness: float
    commission: float
    position: PositionErrors
    dbh: DbhErrors

    def to_dict(self) -> dict:
        return _clean(
            {
                "label": self.label,
                "reference": self.reference,
                "matched_reference": self.matched_reference,
                "detected": self.detected,
                "matched_detected": self.matched_detected,
                "completeness": self.completeness,
                "correctness": self.correctness,
                "commission": self.commission,
                "position_m": {
                    "n": self.position.n,
                    "mean": self.position.mean_m,
                    "rmse": self.position.rmse_m,
                    "bias_dx": self.position.bias_dx_m,
                    "bias_dy": self.position.bias_dy_m,
                    "max": self.position.max_m,
                },
                "dbh": {
                    "n": self.dbh.n,
                    "rmse_m": self.dbh.rmse_m,
                    "bias_m": self.dbh.bias_m,
                    "rmse_pct": self.dbh.rmse_pct,
                    "bias_pct": self.dbh.bias_pct,
                },
            }
        )


@dataclass(frozen=True)
class StemSetAccuracy:
    """One stem set (before or after the correction) against the reference.

    Attributes
    ----------
    overall : all stems.
    by_class : one per DBH class of :class:`ReportParams`.
    match : the pairs.
    dx_m, dy_m, dbh_error_m : (n_detected,) per detected stem, NaN when unmatched.
    """

    overall: DetectionAccuracy
    by_class: tuple[DetectionAccuracy, ...]
    match: StemMatch
    dx_m: F64
    dy_m: F64
    dbh_error_m: F64

    def to_dict(self) -> dict:
        return {**self.overall.to_dict(), "by_dbh_class": [c.to_dict() for c in self.by_class]}


def _fraction(part: int, whole: int) -> float:
    return part / whole if whole else math.nan


def _accuracy(
    label: str,
    ref_in: NDArray[np.bool_],
    det_in: NDArray[np.bool_],
    pair_in: NDArray[np.bool_],
    match: StemMatch,
    counted_ref: NDArray[np.bool_],
    dx: F64,
    dy: F64,
    det_dbh: F64,
    ref_dbh: F64,
) -> DetectionAccuracy:
    n_ref = int(np.count_nonzero(ref_in & counted_ref))
    matched_ref = np.zeros(len(ref_in), bool)
    matched_ref[match.reference] = True
    n_ref_matched = int(np.count_nonzero(ref_in & counted_ref & matched_ref))
    matched_det = np.zeros(len(det_in), bool)
    matched_det[match.detected] = True
    n_det, n_det_matched = int(np.count_nonzero(det_in)), int(np.count_nonzero(det_in & matched_det))
    correctness = _fraction(n_det_matched, n_det)
    d, r = match.detected[pair_in], match.reference[pair_in]
    return DetectionAccuracy(
        label,
        n_ref,
        n_ref_matched,
        n_det,
        n_det_matched,
        _fraction(n_ref_matched, n_ref),
        correctness,
        1.0 - correctness,
        PositionErrors.of(dx[d], dy[d]),
        DbhErrors.of(det_dbh[d], ref_dbh[r]),
    )


def stem_accuracy(
    detected_xy_m: Points2,
    detected_dbh_m: F64,
    reference_xy_m: Points2,
    reference_dbh_m: F64,
    params: ReportParams = ReportParams(),
) -> StemSetAccuracy:
    """Match detected stems to the reference and measure completeness, correctness and errors.

    Parameters
    ----------
    detected_xy_m : (n, 2) detected stem centres at 1.3 m, local metres.
    detected_dbh_m : (n,) their DBH, metres.
    reference_xy_m : (k, 2) reference stem centres, same frame.
    reference_dbh_m : (k,) reference DBH, metres.
    params : gate, detection limit and DBH classes.

    Returns
    -------
    StemSetAccuracy
    """
    det_xy = np.asarray(detected_xy_m, dtype=np.float64).reshape(-1, 2)
    ref_xy = np.asarray(reference_xy_m, dtype=np.float64).reshape(-1, 2)
    det_dbh, ref_dbh = np.asarray(detected_dbh_m, dtype=np.float64), np.asarray(reference_dbh_m, dtype=np.float64)
    match = match_stems(det_xy, ref_xy, params.gate_m)
    dx, dy, dbh_err = (np.full(len(det_xy), np.nan) for _ in range(3))
    dx[match.detected], dy[match.detected] = (det_xy[match.detected] - ref_xy[match.reference]).T
    dbh_err[match.detected] = det_dbh[match.detected] - ref_dbh[match.reference]
    counted = ref_dbh >= params.detection_limit_m
    every_ref, every_det = np.ones(len(ref_xy), bool), np.ones(len(det_xy), bool)
    overall = _accuracy(
        "all", every_ref, every_det, np.ones(len(match), bool), match, counted, dx, dy, det_dbh, ref_dbh
    )
    edges = np.array([*params.dbh_class_edges_m, np.inf])
    classes = []
    for label, lo, hi in zip(params.class_labels(), edges[:-1], edges[1:]):
        ref_in = (ref_dbh >= lo) & (ref_dbh < hi)
        det_in = (det_dbh >= lo) & (det_dbh < hi)
        classes.append(
            _accuracy(label, ref_in, det_in, ref_in[match.reference], match, counted, dx, dy, det_dbh, ref_dbh)
        )
    return StemSetAccuracy(overall, tuple(classes), match, dx, dy, dbh_err)


def error_histograms(
    position_before_m: F64 | None, position_after_m: F64, dbh_before_m: F64 | None, dbh_after_m: F64, gate_m: float
) -> dict:
    """Counts of matched stems' position and DBH errors in shared bins, before and after.

    Position bins run 0 → gate in 20 steps; DBH bins are symmetric about 0, wide enough for 1.5 × the
    95th percentile of |error| (at least ±2 cm), with the few larger errors counted in the end bins.
    Returns JSON-ready lists (metres); "before" counts are None without a before set.
    """
    pos_edges = np.linspace(0.0, gate_m, 21)
    dbh = [d for d in (dbh_before_m, dbh_after_m) if d is not None and len(d)]
    every = np.abs(np.concatenate(dbh)) if dbh else np.zeros(1)
    lim = max(0.02, float(np.ceil(np.percentile(every, 95) * 1.5 * 100)) / 100)
    dbh_edges = np.linspace(-lim, lim, 25)

    def counts(values, edges, clip):
        if values is None:
            return None
        v = np.clip(values, edges[0], edges[-1]) if clip else values
        return np.histogram(v, bins=edges)[0].tolist()

    return _clean(
        {
            "position_error_edges_m": np.round(pos_edges, 6),
            "position_error_before": counts(position_before_m, pos_edges, False),
            "position_error_after": counts(position_after_m, pos_edges, False),
            "dbh_error_edges_m": np.round(dbh_edges, 6),
            "dbh_error_before": counts(dbh_before_m, dbh_edges, True),
            "dbh_error_after": counts(dbh_after_m, dbh_edges, True),
            "dbh_errors_beyond_edges": int(np.count_nonzero(every > lim)) if dbh else 0,
        }
    )


# --- trajectory ----------------------------------------------------------------------------------------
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
    return _clean(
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
    from ..geometry.pose import rpy_deg_from_rotation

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
                "series": _clean(series),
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
                "series": _clean(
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
