"""The accuracy report of a correction run, read as the method.

folder → reference (checked against the survey's extent) → stems before/after against the reference
→ trajectory correction and errors against a truth → figures → files (report.html, report.json last).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..frontend.passes import CROP_HALF_M, pass_offset_summary
from ..geometry.pose import Trajectory
from ..io.stems_table import StemTable, check_stems_in_extent, read_reference_stems
from .folder import RunFolder, read_run_folder, stem_columns_with_match, write_report_files
from .metrics import (
    ReportParams,
    StemSetAccuracy,
    TrajectoryAccuracy,
    auto_arrow_scale,
    error_histograms,
    inside_stand,
    json_ready,
    stem_accuracy,
    thin_index,
    trajectory_accuracy,
)

logger = logging.getLogger(__name__)

SCHEMA_VERSION = 1
TRAJECTORY_EXTENT_MARGIN_M = 60.0  # without the cloud's extent: the trajectory's, widened by a scanner's reach
SOFTWARE = ("forestslam", "numpy", "scipy", "gtsam", "laspy", "matplotlib", "pyvista")


def software_versions() -> dict[str, str]:
    """Installed versions of the packages the results depend on ('not installed' when absent)."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in SOFTWARE:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    from .. import __version__

    out["forestslam"] = __version__
    return out


def read_reference(
    path: str | Path,
    *,
    origin_m,
    extent_min_xy_m,
    extent_max_xy_m,
    margin_m: float,
    extent_name: str = "the cloud's extent",
) -> StemTable:
    """Read a reference stem table and check every stem lies within ``margin_m`` of the survey.

    Raises
    ------
    InputFormatError
        Malformed rows (see :func:`forestslam.io.stems_table.read_reference_stems`) or a stem far
        outside the survey, each naming the line.
    """
    table = read_reference_stems(path, origin_m=origin_m)
    check_stems_in_extent(table, path, extent_min_xy_m, extent_max_xy_m, margin_m=margin_m, what=extent_name)
    return table


def check_report_inputs(
    survey_path: str | Path,
    reference: str | Path | None = None,
    truth_trajectory: str | Path | None = None,
    params: ReportParams | None = None,
) -> None:
    """Check a reference and a truth trajectory before a long correction, so bad rows fail fast."""
    from ..io.las_header import read_las_info
    from ..io.trajectory import read_trajectory

    params = params or ReportParams()
    info = read_las_info(survey_path)
    if reference is not None:
        read_reference(
            reference,
            origin_m=info.default_origin(),
            extent_min_xy_m=info.mins[:2],
            extent_max_xy_m=info.maxs[:2],
            margin_m=params.reference_margin_m,
            extent_name=f"the extent of {info.path.name}",
        )
    if truth_trajectory is not None:
        read_trajectory(truth_trajectory, origin_m=info.default_origin())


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


def _survey_extent(run: RunFolder, margin_m: float) -> tuple[np.ndarray, np.ndarray, float, str]:
    extent = run.inputs.get("survey_extent_m")
    if extent is not None:
        return np.asarray(extent["min"][:2]), np.asarray(extent["max"][:2]), margin_m, "the cloud's extent"
    xy = run.input_trajectory.xyz_m[:, :2] + run.origin_m[:2]
    return (
        xy.min(axis=0),
        xy.max(axis=0),
        margin_m + TRAJECTORY_EXTENT_MARGIN_M,
        f"the trajectory's extent widened by {TRAJECTORY_EXTENT_MARGIN_M:g} m",
    )


def _match_columns(acc: StemSetAccuracy, reference: StemTable, n: int) -> dict[str, np.ndarray]:
    ref_of = acc.match.reference_of_detected(n)
    return {
        "ref_id": np.where(ref_of >= 0, reference.id[np.maximum(ref_of, 0)] if len(reference) else "", ""),
        "dx": acc.dx_m,
        "dy": acc.dy_m,
        "error_m": np.hypot(acc.dx_m, acc.dy_m),
        "dbh_error_m": acc.dbh_error_m,
    }


def _stem_warnings(
    before: StemSetAccuracy | None, after: StemSetAccuracy, reference: StemTable, params: ReportParams
) -> list[str]:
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


def _control_warnings(control: dict | None, reference: StemTable) -> list[str]:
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


def _trajectory_warnings(run: RunFolder, traj: TrajectoryAccuracy, truth: Trajectory | None) -> list[str]:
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


def _stem_map_numbers(
    reference: StemTable, before: StemSetAccuracy | None, after: StemSetAccuracy, scale: float
) -> dict:
    def per_reference(acc: StemSetAccuracy | None) -> tuple[np.ndarray, np.ndarray]:
        dx, dy = np.full(len(reference), np.nan), np.full(len(reference), np.nan)
        if acc is not None:
            dx[acc.match.reference] = acc.dx_m[acc.match.detected]
            dy[acc.match.reference] = acc.dy_m[acc.match.detected]
        return np.round(dx, 4), np.round(dy, 4)

    bdx, bdy = per_reference(before)
    adx, ady = per_reference(after)
    return {
        "arrow_scale": scale,
        "reference_id": reference.id.tolist(),
        "before_dx_m": bdx,
        "before_dy_m": bdy,
        "after_dx_m": adx,
        "after_dy_m": ady,
    }


def accuracy_report(
    out_dir: str | Path,
    reference: str | Path | None = None,
    truth_trajectory: str | Path | None = None,
    *,
    trajectory: str | Path | None = None,
    params: ReportParams | None = None,
    render_3d: bool = True,
) -> AccuracyReport:
    """Measure a correction run against a reference and a truth, and write its report.

    Reads the output folder of ``forestslam correct`` and writes into it ``report.html`` (one
    self-contained file), the ``accuracy`` section of ``report.json`` (written last), and, with a
    reference, ``stems.csv``/``stems_input.csv`` with match columns (ref_id, dx, dy, error_m,
    dbh_error_m) and ``stems.geojson``.

    Parameters
    ----------
    out_dir : output folder of ``forestslam correct``.
    reference : reference stem table (CSV ``id,x,y,dbh[,z]``, world metres), or None.
    truth_trajectory : the true trajectory (same format and time base as the input), or None.
    trajectory : the input trajectory; None → the path report.json records.
    params : gate, detection limit, DBH classes, arrow scale; defaults when None.
    render_3d : draw the 3D view (pyvista, off screen); skipped with a warning when it cannot render.

    Returns
    -------
    AccuracyReport

    Raises
    ------
    InputFormatError
        A missing or malformed folder file, reference row or truth trajectory (the message names it).
    """
    from ..io.trajectory import read_trajectory
    from .html import render_html

    params = params or ReportParams()
    warnings: list[str] = []
    # 1. The run folder: report.json, stem tables, both trajectories, the slice data.
    run = read_run_folder(out_dir, trajectory)
    for name in run.missing:
        warnings.append(
            f"{name} is missing from {run.path} (written by an older forestslam?): the figures and "
            "numbers that need it are left out; rerun forestslam correct to get them."
        )
    # 2. The reference, checked against the survey; the truth in the run's frame.
    ref = None
    if reference is not None:
        lo, hi, margin, what = _survey_extent(run, params.reference_margin_m)
        ref = read_reference(
            reference, origin_m=run.origin_m, extent_min_xy_m=lo, extent_max_xy_m=hi, margin_m=margin, extent_name=what
        )
    truth = read_trajectory(truth_trajectory, origin_m=run.origin_m) if truth_trajectory is not None else None
    # 3. Stems before and after against the reference.
    after_tab, before_tab = run.stems_after, run.stems_before
    before = after = None
    if ref is not None:
        after = stem_accuracy(after_tab.xy_m, after_tab.dbh_m, ref.xy_m, ref.dbh_m, params)
        if before_tab is not None:
            before = stem_accuracy(before_tab.xy_m, before_tab.dbh_m, ref.xy_m, ref.dbh_m, params)
        warnings += _stem_warnings(before, after, ref, params)
        warnings += _control_warnings(run.report.get("control"), ref)
    # 4. The trajectory: correction over time; errors against the truth, overall and in the stand.
    stand_xy = ref.xy_m if ref is not None else after_tab.xy_m
    traj = trajectory_accuracy(run.input_trajectory, run.corrected_trajectory, truth, stand_xy)
    warnings += _trajectory_warnings(run, traj, truth)
    if ref is None:
        warnings.append("No reference stems were given: stem completeness, correctness and errors are not measured.")
    # 5. Figures, each drawn from the numbers report.json keeps.
    figures, numbers, scale, notes = _draw_figures(run, ref, before, after, traj, params, render_3d)
    warnings += notes
    double = pass_offset_summary(run.data) if run.data is not None and run.data.examples else None
    # 6. Files: stem tables with match columns, GeoJSON, report.html, then report.json.
    inputs = {
        "reference": None if reference is None else str(reference),
        "truth_trajectory": None if truth_trajectory is None else str(truth_trajectory),
        "trajectory": str(run.input_trajectory_path),
    }
    params_used = dataclasses.replace(params, arrow_scale=scale)
    result = AccuracyReport(
        params_used,
        0 if ref is None else len(ref),
        0 if ref is None else int(np.count_nonzero(ref.dbh_m >= params.detection_limit_m)),
        before,
        after,
        traj,
        double,
        figures,
        json_ready(numbers),
        tuple(warnings),
        inputs,
        {},
        software_versions(),
    )
    tables: dict[str, dict] = {}
    geojson = None
    if ref is not None and after is not None:  # after is measured whenever there is a reference
        tables["stems.csv"] = stem_columns_with_match(after_tab, _match_columns(after, ref, len(after_tab)))
        if before is not None and before_tab is not None:
            tables["stems_input.csv"] = stem_columns_with_match(
                before_tab, _match_columns(before, ref, len(before_tab))
            )
        geojson = {"name": "stems.geojson", "columns": tables["stems.csv"], "epsg": run.inputs.get("epsg")}
    report = {**run.report, "accuracy": result.to_dict()}
    html = render_html(report, figures)
    protect = tuple(
        p for p in (reference, truth_trajectory, run.input_trajectory_path, run.inputs.get("survey")) if p is not None
    )
    written = write_report_files(
        run.path, html=html, report=report, stem_tables=tables, geojson=geojson, origin_m=run.origin_m, protect=protect
    )
    return dataclasses.replace(result, outputs=written)


def _shifts(before: StemTable | None, after: StemTable) -> np.ndarray:
    """Distance from each corrected stem to the nearest stem of the input cloud within 1 m (NaN beyond)."""
    from scipy.spatial import cKDTree

    if before is None or len(before) == 0 or len(after) == 0:
        return np.empty(0)
    d, _ = cKDTree(before.xy_m).query(after.xy_m, distance_upper_bound=1.0)
    return np.where(np.isfinite(d), d, np.nan)


def _draw_figures(
    run: RunFolder,
    ref: StemTable | None,
    before: StemSetAccuracy | None,
    after: StemSetAccuracy | None,
    traj: TrajectoryAccuracy,
    params: ReportParams,
    render_3d: bool,
) -> tuple[dict[str, bytes], dict, float, list[str]]:
    """Every figure the data allow: (name → PNG, name → its numbers, arrow scale used, warnings)."""
    from . import figures as fig

    figures: dict[str, bytes] = {}
    numbers: dict = {}
    notes: list[str] = []
    after_tab, before_tab = run.stems_after, run.stems_before
    # Stem map: errors exaggerated by a stated factor.
    if ref is not None and after is not None:  # after is measured whenever there is a reference
        scale = params.arrow_scale or auto_arrow_scale(
            (before if before is not None else after).match.distance_m, ref.xy_m
        )
        numbers["stem_map"] = _stem_map_numbers(ref, before, after, scale)
    else:
        scale = params.arrow_scale or auto_arrow_scale(_shifts(before_tab, after_tab), after_tab.xy_m)
        numbers["stem_map"] = {"arrow_scale": scale}
    idx = thin_index(len(run.input_trajectory), 2000)
    figures["stem_map"] = fig.stem_map_png(
        reference_xy_m=None if ref is None else ref.xy_m,
        reference_dbh_m=None if ref is None else ref.dbh_m,
        detected_before_xy_m=None if before_tab is None else before_tab.xy_m,
        reference_of_before=(
            None if before is None or before_tab is None else before.match.reference_of_detected(len(before_tab))
        ),
        detected_after_xy_m=after_tab.xy_m,
        reference_of_after=None if after is None else after.match.reference_of_detected(len(after_tab)),
        trajectory_xy_m=run.input_trajectory.xyz_m[idx, :2],
        arrow_scale=scale,
        detection_limit_m=params.detection_limit_m,
        origin_xy_m=run.origin_m[:2],
    )
    # Error histograms, before and after in the same bins.
    if after is not None:
        hist = error_histograms(
            None if before is None else before.match.distance_m,
            after.match.distance_m,
            None if before is None else before.dbh_error_m[before.match.detected],
            after.dbh_error_m[after.match.detected],
            params.gate_m,
        )
        numbers["error_histograms"] = hist
        stats = {"before": None if before is None else before.overall.to_dict(), "after": after.overall.to_dict()}
        figures["error_histograms"] = fig.error_histograms_png(hist, stats, params.gate_m)
    # Trajectory: the correction against the 1-σ; the errors against the truth.
    traj_dict = traj.to_dict()
    stand = inside_stand(run.corrected_trajectory.xyz_m[:, :2], ref.xy_m if ref is not None else after_tab.xy_m)
    stand = stand[thin_index(len(traj.correction))]
    numbers["correction"] = {"series": "trajectory.correction.series", "in_stand": stand.tolist()}
    figures["correction"] = fig.correction_png(traj_dict["correction"]["series"], stand)
    if "error" in traj_dict:
        numbers["trajectory_error"] = {"series": "trajectory.error.series"}
        figures["trajectory_error"] = fig.trajectory_error_png(traj_dict["error"])
    # Double stems: slice points of the example stems, in 2D and in 3D.
    if run.data is not None and run.data.examples:
        ex = run.data.examples
        numbers["slice_examples"] = [
            {
                "stem_id": e.stem_id,
                "dbh_m": 2 * e.radius_m,
                "passes": len(e.pass_start_s),
                "pass_start_s": np.round(e.pass_start_s, 2),
                "offset_before_m": e.offset_before_m,
                "offset_after_m": e.offset_after_m,
                "stems_found_before": len(e.before_circles),
            }
            for e in ex
        ]
        figures["slice_examples"] = fig.slice_examples_png(ex)
        numbers["slice_3d"] = {
            "stem_id": ex[0].stem_id,
            "points": len(run.data.slice_after_xyz_m),
            "crop_half_m": CROP_HALF_M,
            "rendered": False,
        }
        if render_3d:
            try:
                figures["slice_3d"] = fig.slice_3d_png(
                    run.data.slice_before_xyz_m, run.data.slice_after_xyz_m, run.data.slice_time_s
                )
                numbers["slice_3d"]["rendered"] = True
            except fig.RenderUnavailable as exc:
                notes.append(f"The 3D view was left out: {exc}. The other figures do not need it.")
    elif run.data is not None:
        notes.append("No stem was seen on two or more passes in the DBH slice: there is no double stem to show.")
    return figures, numbers, scale, notes
