"""The accuracy report of a correction run, read as the method.

folder → reference (checked against the survey's extent) → stems before/after against the reference
→ trajectory correction and errors against a truth → figures → files (report.html, report.json last).
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Callable

import numpy as np

from ..frontend.passes import CROP_HALF_M, pass_offset_summary
from ..io.stems_table import StemTable, check_stems_in_extent, read_reference_stems
from . import figures as fig
from .accuracy import AccuracyReport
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
from .remarks import control_remarks, missing_file_remarks, stem_remarks, trajectory_remarks

logger = logging.getLogger(__name__)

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


def _stem_map_numbers(
    reference: StemTable, before: StemSetAccuracy | None, after: StemSetAccuracy, scale: float, limit_m: float
) -> dict:
    """The stem map's numbers: each reference stem's errors, and the stems it marks as not found (those
    at or above the detection limit ``limit_m``, before and after the correction)."""

    def not_found(acc: StemSetAccuracy | None) -> list | None:
        if acc is None:
            return None
        missed = np.ones(len(reference), bool)
        missed[acc.match.reference] = False
        return reference.id[missed & (reference.dbh_m >= limit_m)].tolist()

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
        "not_found_before_id": not_found(before),
        "not_found_after_id": not_found(after),
    }


def accuracy_report(
    out_dir: str | Path,
    reference: str | Path | None = None,
    truth_trajectory: str | Path | None = None,
    *,
    trajectory: str | Path | None = None,
    params: ReportParams | None = None,
    render_3d: bool = True,
    progress: Callable[[int, int], None] | None = None,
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
    progress : optional ``progress(done_steps, total_steps)``, called as each step (the inputs, the
        stems, the trajectory, each figure, the files) is done, and with 0 at the start.

    Returns
    -------
    AccuracyReport

    Raises
    ------
    InputFormatError
        A missing or malformed folder file, reference row or truth trajectory (the message names it).
    """
    from ..io.trajectory import read_trajectory

    params = params or ReportParams()
    step = _Steps(progress)
    # 1. The run folder: report.json, stem tables, both trajectories, the slice data.
    run = read_run_folder(out_dir, trajectory)
    step.planned(4 + _figure_count(run, reference is not None, truth_trajectory is not None, render_3d))
    warnings = missing_file_remarks(run)
    # 2. The reference, checked against the survey; the truth in the run's frame.
    ref = None
    if reference is not None:
        lo, hi, margin, what = _survey_extent(run, params.reference_margin_m)
        ref = read_reference(
            reference, origin_m=run.origin_m, extent_min_xy_m=lo, extent_max_xy_m=hi, margin_m=margin, extent_name=what
        )
    truth = read_trajectory(truth_trajectory, origin_m=run.origin_m) if truth_trajectory is not None else None
    step()
    # 3. Stems before and after against the reference.
    before = after = None
    if ref is not None:
        before, after = _stems_against_reference(run, ref, params)
        warnings += stem_remarks(before, after, ref, params)
        warnings += control_remarks(run.report.get("control"), ref)
    step()
    # 4. The trajectory: correction over time; errors against the truth, overall and in the stand.
    stand_xy = ref.xy_m if ref is not None else run.stems_after.xy_m
    traj = trajectory_accuracy(run.input_trajectory, run.corrected_trajectory, truth, stand_xy)
    warnings += trajectory_remarks(run, traj, truth)
    step()
    if ref is None:
        warnings.append("No reference stems were given: stem completeness, correctness and errors are not measured.")
    # 5. Figures, each drawn from the numbers report.json keeps.
    figures, numbers, scale, notes = _draw_figures(run, ref, before, after, traj, params, render_3d, step)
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
    protect = tuple(
        p for p in (reference, truth_trajectory, run.input_trajectory_path, run.inputs.get("survey")) if p is not None
    )
    result = dataclasses.replace(result, outputs=_write_report(run, result, ref, protect))
    step.finished()
    return result


class _Steps:
    """The report's steps for ``progress(done, total)``: ``planned(n)`` (reports 0 of n), then a call per step."""

    def __init__(self, progress: Callable[[int, int], None] | None):
        self.progress, self.done, self.total = progress, 0, 1

    def planned(self, total: int) -> None:
        self.total = total
        self._report()

    def __call__(self) -> None:
        self.done = min(self.done + 1, self.total - 1)  # the last step is the files: finished()
        self._report()

    def finished(self) -> None:
        self.done = self.total
        self._report()

    def _report(self) -> None:
        if self.progress is not None:
            self.progress(self.done, self.total)


def _figure_count(run: RunFolder, reference: bool, truth: bool, render_3d: bool) -> int:
    """How many figures :func:`_draw_figures` will draw (the 3D view counted even if it fails to render)."""
    examples = run.data is not None and bool(run.data.examples)
    return 2 + reference + truth + examples * (1 + render_3d)


def _stems_against_reference(
    run: RunFolder, ref: StemTable, params: ReportParams
) -> tuple[StemSetAccuracy | None, StemSetAccuracy]:
    """The input's stems (None when the folder lacks them) and the corrected cloud's against the reference."""
    after_tab, before_tab = run.stems_after, run.stems_before
    after = stem_accuracy(after_tab.xy_m, after_tab.dbh_m, ref.xy_m, ref.dbh_m, params)
    before = None
    if before_tab is not None:
        before = stem_accuracy(before_tab.xy_m, before_tab.dbh_m, ref.xy_m, ref.dbh_m, params)
    return before, after


def _write_report(run: RunFolder, result: AccuracyReport, ref: StemTable | None, protect: tuple) -> dict:
    """Stem tables with match columns and GeoJSON (with a reference), report.html, then report.json."""
    from .html import render_html

    after_tab, before_tab = run.stems_after, run.stems_before
    before, after = result.before, result.after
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
    html = render_html(report, result.figures)
    return write_report_files(
        run.path, html=html, report=report, stem_tables=tables, geojson=geojson, origin_m=run.origin_m, protect=protect
    )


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
    step: Callable[[], None],
) -> tuple[dict[str, bytes], dict, float, list[str]]:
    """Every figure the data allow: (name → PNG, name → its numbers, arrow scale used, warnings); ``step()``
    after each."""
    figures: dict[str, bytes] = {}
    numbers: dict = {}
    notes: list[str] = []
    # Stem map: errors exaggerated by a stated factor.
    scale, numbers["stem_map"], figures["stem_map"] = _stem_map(run, ref, before, after, params)
    step()
    # Error histograms, before and after in the same bins.
    if after is not None:
        numbers["error_histograms"], figures["error_histograms"] = _error_histograms(before, after, params)
        step()
    # Trajectory: the correction against the 1-σ; the errors against the truth.
    traj_dict = traj.to_dict()
    stand = inside_stand(run.corrected_trajectory.xyz_m[:, :2], ref.xy_m if ref is not None else run.stems_after.xy_m)
    stand = stand[thin_index(len(traj.correction))]
    numbers["correction"] = {"series": "trajectory.correction.series", "in_stand": stand.tolist()}
    figures["correction"] = fig.correction_png(traj_dict["correction"]["series"], stand)
    step()
    if "error" in traj_dict:
        numbers["trajectory_error"] = {"series": "trajectory.error.series"}
        figures["trajectory_error"] = fig.trajectory_error_png(traj_dict["error"])
        step()
    # Double stems: slice points of the example stems, in 2D and in 3D.
    if run.data is not None and run.data.examples:
        notes += _double_stem_figures(run.data, render_3d, figures, numbers, step)
    elif run.data is not None:
        notes.append("No stem was seen on two or more passes in the DBH slice: there is no double stem to show.")
    return figures, numbers, scale, notes


def _stem_map(
    run: RunFolder,
    ref: StemTable | None,
    before: StemSetAccuracy | None,
    after: StemSetAccuracy | None,
    params: ReportParams,
) -> tuple[float, dict, bytes]:
    """(arrow scale, numbers, PNG) of the stem map: the scale given, or one fitted to the errors or shifts."""
    after_tab, before_tab = run.stems_after, run.stems_before
    if ref is not None and after is not None:  # after is measured whenever there is a reference
        scale = params.arrow_scale or auto_arrow_scale(
            (before if before is not None else after).match.distance_m, ref.xy_m
        )
        numbers = _stem_map_numbers(ref, before, after, scale, params.detection_limit_m)
    else:
        scale = params.arrow_scale or auto_arrow_scale(_shifts(before_tab, after_tab), after_tab.xy_m)
        numbers = {"arrow_scale": scale}
    idx = thin_index(len(run.input_trajectory), 2000)
    png = fig.stem_map_png(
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
    return scale, numbers, png


def _error_histograms(
    before: StemSetAccuracy | None, after: StemSetAccuracy, params: ReportParams
) -> tuple[dict, bytes]:
    """(numbers, PNG) of the position and DBH error histograms, before and after in the same bins."""
    hist = error_histograms(
        None if before is None else before.match.distance_m,
        after.match.distance_m,
        None if before is None else before.dbh_error_m[before.match.detected],
        after.dbh_error_m[after.match.detected],
        params.gate_m,
    )
    stats = {"before": None if before is None else before.overall.to_dict(), "after": after.overall.to_dict()}
    return hist, fig.error_histograms_png(hist, stats, params.gate_m)


def _double_stem_figures(
    data, render_3d: bool, figures: dict[str, bytes], numbers: dict, step: Callable[[], None]
) -> list[str]:
    """The example stems' slices in 2D and, when it renders here, in 3D, into ``figures`` and ``numbers``;
    returns the remark when the 3D view is left out."""
    ex = data.examples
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
    step()
    # The 3D view: one colour per pass of the first example stem, as in the 2D figure; axes in metres.
    passes, labels = fig.passes_of_points(ex[0], data.slice_time_s)
    numbers["slice_3d"] = {
        "stem_id": ex[0].stem_id,
        "points": len(data.slice_after_xyz_m),
        "crop_half_m": CROP_HALF_M,
        "colour": "pass",
        "legend": labels,
        "points_per_pass": np.bincount(passes, minlength=len(labels)),
        "axes_unit": "m",
        "rendered": False,
    }
    if not render_3d:
        return []
    try:
        figures["slice_3d"] = fig.slice_3d_png(data.slice_before_xyz_m, data.slice_after_xyz_m, passes, labels)
    except fig.RenderUnavailable as exc:
        return [f"The 3D view was left out: {exc}. The other figures do not need it."]
    finally:
        step()
    numbers["slice_3d"]["rendered"] = True
    return []
