"""The accuracy report as a value: its numbers, figures and remarks; report.json's ``accuracy`` section."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from .metrics import ReportParams, StemSetAccuracy, TrajectoryAccuracy, json_ready

SCHEMA_VERSION = 1


@dataclass(frozen=True)
class AccuracyReport:
    """How good the stem map and the trajectory are, before and after the correction.

    Attributes
    ----------
    params : what was measured against (gate, detection limit, DBH classes, arrow scale used).
    reference_total, reference_counted : reference stems, and those at or above the detection limit.
    before, after : stems of the input and of the corrected cloud against the reference (None
        without a reference; ``before`` also None when the folder lacks stems_input.csv).
    trajectory : correction magnitude and, with a truth, errors before and after.
    double_stems : pass-to-pass offsets before/after (see :func:`forestslam.frontend.passes.pass_offset_summary`).
    figures : figure name → PNG bytes.
    figure_numbers : the numbers each figure draws, JSON-ready.
    warnings : plain-words remarks (also in the report).
    inputs : the files used.
    outputs : file name → path written.
    software : package versions.
    """

    params: ReportParams
    reference_total: int
    reference_counted: int
    before: StemSetAccuracy | None
    after: StemSetAccuracy | None
    trajectory: TrajectoryAccuracy
    double_stems: dict | None
    figures: dict[str, bytes] = field(repr=False)
    figure_numbers: dict = field(repr=False)
    warnings: tuple[str, ...]
    inputs: dict
    outputs: dict
    software: dict

    def to_dict(self) -> dict:
        """The ``accuracy`` section of report.json (stable keys, see the README)."""
        stems = None
        if self.after is not None:
            stems = {
                "reference": {
                    "total": self.reference_total,
                    "counted": self.reference_counted,
                    "below_detection_limit": self.reference_total - self.reference_counted,
                },
                "before": None if self.before is None else self.before.to_dict(),
                "after": self.after.to_dict(),
            }
        return json_ready(
            {
                "schema": SCHEMA_VERSION,
                "parameters": {**dataclasses.asdict(self.params), "dbh_class_labels": self.params.class_labels()},
                "inputs": self.inputs,
                "stems": stems,
                "double_stems": self.double_stems,
                "trajectory": self.trajectory.to_dict(),
                "figures": self.figure_numbers,
                "warnings": list(self.warnings),
                "software": self.software,
                "outputs": self.outputs,
            }
        )

    def summary_lines(self) -> list[str]:
        """A few lines for a terminal: the headline numbers before → after."""
        lines = []

        def pct(v):
            return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f} %"

        def cm(v):
            return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f} cm"

        if self.after is not None:
            a, b = self.after.overall, self.before.overall if self.before is not None else None

            def arrow(f):
                return f"{f(b)} → {f(a)}" if b is not None else f(a)

            lines.append(
                f"  stems vs reference ({self.reference_counted} stems ≥ "
                f"{100 * self.params.detection_limit_m:g} cm): completeness "
                f"{arrow(lambda s: pct(s.completeness))}, correctness {arrow(lambda s: pct(s.correctness))}"
            )
            lines.append(
                f"  stem position RMSE {arrow(lambda s: cm(s.position.rmse_m))}, DBH RMSE "
                f"{arrow(lambda s: cm(s.dbh.rmse_m))}" + (" (before → after)" if b is not None else "")
            )
        if self.trajectory.error_before is not None:
            t = self.trajectory.to_dict()["error"]["in_stand"]
            lines.append(
                f"  trajectory horizontal RMSE in the stand {cm(t['before']['horizontal_m']['rmse'])} → "
                f"{cm(t['after']['horizontal_m']['rmse'])}"
            )
        for w in self.warnings:
            lines.append(f"  note: {w}")
        if "report.html" in self.outputs:
            lines.append(f"  report: {self.outputs['report.html']}")
        return lines
