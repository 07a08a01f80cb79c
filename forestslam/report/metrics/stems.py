"""How well detected stems reproduce the reference: completeness, correctness, position and DBH errors."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .matching import StemMatch, match_stems
from .params import ReportParams
from .values import F64, Points2, json_ready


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
        return json_ready(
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

    return json_ready(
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
