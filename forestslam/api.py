"""The public API's whole jobs: each call does what one command does, output folder included."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from pathlib import Path

from .config import Config
from .frontend.stems import StemFits
from .pipeline import CorrectionResult, Progress


def correct(
    survey_path: str | Path,
    trajectory_path: str | Path,
    out_dir: str | Path | None = None,
    config: Config | None = None,
    progress: Progress | None = None,
    control_path: str | Path | None = None,
    *,
    reference: str | Path | None = None,
    truth_trajectory: str | Path | None = None,
    overwrite: bool = False,
    smrmsg_path: str | Path | None = None,
    crs: str | None = None,
    geoid_offset_m: float | None = None,
    trajectory_format: str | Sequence[str] | None = None,
) -> CorrectionResult:
    """Correct a survey's trajectory with its stems; write the corrected cloud, tables and report.

    Parameters
    ----------
    survey_path : LAS/LAZ cloud georeferenced with ``trajectory_path``.
    trajectory_path : the GNSS-IMU solution: a trajectory CSV or TUM file, or an Applanix SBET.
    out_dir : output folder, created: ``corrected.laz``, ``trajectory_corrected.csv``,
        ``trajectory_corrected.tum``, ``stems.csv``, ``stems_input.csv``, ``report_data.npz``,
        ``report.json``, ``config.toml`` (with an SBET input also ``trajectory_corrected_sbet.out``; with a
        reference or truth, the accuracy report). It appears complete or not at all; None computes
        without writing.
    config : configuration; defaults when None.
    progress : optional ``progress(stage, done, total)``: stages "ground", "slices" and "reproject" count
        points, "stems" and "report" steps, "optimize" rounds; each reports 0 when it starts.
    control_path : optional control stems, surveyed independently (CSV ``id,x,y,dbh[,z][,sigma_xy]``,
        world metres at 1.3 m, same CRS as the cloud): where they can be tied to stems of the corrected
        cloud one to one, they hold the stand's absolute position instead of the GNSS alone.
    reference : optional reference stems (CSV ``id,x,y,dbh[,z]``) to measure the stem map against.
    truth_trajectory : optional true trajectory (same format and time base) to measure trajectory errors.
    overwrite : replace a non-empty ``out_dir`` as a whole (refused otherwise).
    smrmsg_path, crs, geoid_offset_m : for an Applanix SBET trajectory (``*.out``, found by name or
        content): its smrmsg accuracy file (the 1-σ columns), the map CRS when the cloud names none
        (e.g. ``"EPSG:3067"``), and the geoid height N that turns ellipsoidal heights into the cloud's
        (z = h − N; None: not given, z = h, and a warning when the sensor then sits implausibly high above
        the ground in the cloud; 0 says the cloud's heights are ellipsoidal too).
    trajectory_format : the corrected trajectory's formats beyond the csv and tum always written, one name
        or several: ``"kitti"`` (``trajectory_corrected_kitti.txt``, 12 numbers a pose, local metres, and
        ``trajectory_corrected_kitti_times.txt``), ``"sbet"`` (``trajectory_corrected_sbet.out``; needs a
        CRS, the cloud's or ``crs``); ``"csv"``, ``"tum"`` add nothing.

    Returns
    -------
    CorrectionResult
        With ``accuracy`` (an :class:`~forestslam.report.AccuracyReport`) when a reference or truth was given.
    """
    from .io.output_folder import check_output_target, whole_or_absent
    from .io.sbet_trajectory import SbetOptions
    from .outputs import trajectory_formats
    from .pipeline import correct as run_correction
    from .report import accuracy_report, check_report_inputs

    start = time.perf_counter()
    measured = reference is not None or truth_trajectory is not None
    formats = trajectory_formats(trajectory_format)
    sbet = (
        SbetOptions(None if smrmsg_path is None else Path(smrmsg_path), crs, geoid_offset_m)
        if smrmsg_path is not None or crs is not None or geoid_offset_m is not None
        else None
    )
    if measured and out_dir is None:
        raise ValueError("a reference or truth trajectory is measured from an output folder: give out_dir")
    inputs = tuple(
        Path(p)
        for p in (survey_path, trajectory_path, control_path, reference, truth_trajectory, smrmsg_path)
        if p is not None
    )
    if out_dir is not None:
        check_output_target(out_dir, overwrite=overwrite, inputs=inputs)
    if measured:
        check_report_inputs(survey_path, reference=reference, truth_trajectory=truth_trajectory)
    if out_dir is None:
        return run_correction(survey_path, trajectory_path, None, config, progress, control_path, sbet, formats)
    final = Path(out_dir)
    with whole_or_absent(final, overwrite=overwrite, inputs=inputs) as staging:
        result = run_correction(survey_path, trajectory_path, staging, config, progress, control_path, sbet, formats)
        accuracy, report_s = None, 0.0
        if measured:
            began = time.perf_counter()
            accuracy = accuracy_report(
                staging,
                reference=reference,
                truth_trajectory=truth_trajectory,
                progress=None if progress is None else lambda done, total: progress("report", done, total),
            )
            report_s = time.perf_counter() - began
    outputs = {name: str(final / name) for name in result.outputs}
    timings = {**result.timings_s, "total": time.perf_counter() - start}  # the accuracy report included
    if accuracy is not None:
        accuracy = dataclasses.replace(accuracy, outputs={name: str(final / name) for name in accuracy.outputs})
        timings["report"] = report_s
    return dataclasses.replace(result, outputs=outputs, accuracy=accuracy, timings_s=timings)


def detect_stems(
    las_path: str | Path,
    config: Config | None = None,
    out: str | Path | None = None,
    geojson: str | Path | None = None,
    progress: Progress | None = None,
    overwrite: bool = False,
) -> StemFits:
    """Find the stems in a cloud and measure their DBH at 1.3 m above ground; with ``out``, write the
    stem table (CSV), and with ``geojson`` also the stems as GeoJSON points in the cloud's CRS.

    Existing files are refused unless ``overwrite``; the cloud itself never is an output.
    """
    from .errors import OutputError
    from .frontend.quality import quality_names
    from .frontend.run import detect_stems as find_stems
    from .io.geojson import epsg_from_wkt, write_point_geojson
    from .io.las_header import read_las_info
    from .io.stems_table import write_stem_table

    targets = [Path(p) for p in (out, geojson) if p is not None]
    for target in targets:
        if target.resolve() == Path(las_path).resolve():
            raise OutputError(f"{target} is the input cloud; choose another output")
        if target.exists() and not overwrite:
            raise OutputError(f"{target} exists; pass --overwrite (overwrite=True) to replace it")
    info = read_las_info(las_path) if targets else None
    found = find_stems(las_path, config, progress=progress)
    if out is not None:
        write_stem_table(out, found.columns(), origin_m=found.origin_m, protect=(las_path,))
    if geojson is not None:
        assert info is not None
        columns = found.columns()
        props = {k: v for k, v in columns.items() if k not in ("x", "y", "z")}
        props["quality_flags"] = quality_names(columns["quality"])
        write_point_geojson(
            geojson,
            found.x_m + found.origin_m[0],
            found.y_m + found.origin_m[1],
            props,
            z_m=found.z_m + found.origin_m[2],
            epsg=epsg_from_wkt(info.crs_wkt),
            protect=tuple(p for p in (las_path, out) if p is not None),
        )
    return found


__all__ = ["correct", "detect_stems"]
