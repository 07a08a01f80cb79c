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

Modules by what they measure: ``matching`` (the pairs), ``stems`` (detection and stem errors),
``trajectory`` (the correction and the trajectory's errors); ``params`` (what is measured against) and
``values`` (array types, JSON-ready values).
"""

from .matching import StemMatch, match_stems
from .params import ReportParams, auto_arrow_scale
from .stems import DbhErrors, DetectionAccuracy, PositionErrors, StemSetAccuracy, error_histograms, stem_accuracy
from .trajectory import (
    MAX_SERIES_SAMPLES,
    PoseDifferences,
    TrajectoryAccuracy,
    gnss_sigma,
    inside_stand,
    pose_differences,
    thin_index,
    trajectory_accuracy,
    wrap_deg,
)
from .values import json_ready

__all__ = [
    "MAX_SERIES_SAMPLES",
    "DbhErrors",
    "DetectionAccuracy",
    "PoseDifferences",
    "PositionErrors",
    "ReportParams",
    "StemMatch",
    "StemSetAccuracy",
    "TrajectoryAccuracy",
    "auto_arrow_scale",
    "error_histograms",
    "gnss_sigma",
    "inside_stand",
    "json_ready",
    "match_stems",
    "pose_differences",
    "stem_accuracy",
    "thin_index",
    "trajectory_accuracy",
    "wrap_deg",
]
