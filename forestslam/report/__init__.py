"""Accuracy reports: a stem map and a trajectory against reference stems and a truth, before and after.

>>> import forestslam
>>> rep = forestslam.accuracy_report("out/", reference="reference_stems.csv")          # doctest: +SKIP
>>> rep.after.overall.completeness, rep.to_dict()["stems"]["after"]["position_m"]["rmse"]  # doctest: +SKIP

Modules: ``metrics`` (matching and statistics), ``figures`` (PNG bytes), ``html`` (the page), ``folder``
(the files), ``accuracy`` (the report as a value), ``remarks`` (its plain-words notes), ``api`` (the
orchestrator). Matplotlib and pyvista are imported only when figures are drawn.
"""

from .accuracy import AccuracyReport
from .api import accuracy_report, check_report_inputs, read_reference
from .metrics import ReportParams, match_stems, stem_accuracy, trajectory_accuracy

__all__ = [
    "AccuracyReport",
    "ReportParams",
    "accuracy_report",
    "check_report_inputs",
    "match_stems",
    "read_reference",
    "stem_accuracy",
    "trajectory_accuracy",
]
