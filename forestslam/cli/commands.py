"""The commands: each translates its arguments, calls one API function and prints what its result
says. Errors and interrupts are turned into exit codes and messages once, in :func:`forestslam.cli.main`.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import List, Optional

import typer

from ..errors import OutputError
from ..io.output_folder import check_output_target, whole_or_absent
from . import state as _state_module
from .progress import Stage, StagedProgress

_state = _state_module.STATE

app = typer.Typer(
    name="forestslam",
    help="Correct forest MLS trajectories with stems as Graph-SLAM landmarks.\n\n"
    "Examples:\n\n"
    "  forestslam simulate out/sparse --scene sparse_pine --seed 1\n\n"
    "  forestslam correct out/sparse/survey.laz --trajectory out/sparse/trajectory.csv --out out/sparse/fixed\n\n"
    "  forestslam report out/sparse/fixed --reference out/sparse/reference_stems.csv",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
EXIT_CODES = (
    "Exit codes: 0 success; 1 internal error (a bug: run again with --verbose and report it); 2 bad "
    "input, configuration or output location; 3 nothing to correct (no stem seen on two passes); 4 some "
    "surveys of a batch failed; 130 interrupted (Ctrl-C); 143 terminated (SIGTERM)."
)


@app.callback()
def _main(verbose: bool = typer.Option(False, "--verbose", "-v", help="Log details; show tracebacks of errors.")):
    _state["verbose"] = verbose
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )


@app.command(epilog=EXIT_CODES)
def simulate(
    outdir: Path = typer.Argument(..., help="Folder to write the survey into."),
    scene: str = typer.Option("sparse_pine", help="Scene name from configs/scenes/ or a scene TOML path."),
    scanner: Optional[str] = typer.Option(
        None,
        help="Scanner preset from configs/scanners/ (profiler, tilted_profiler, backpack_spinning) or a "
        "preset TOML path; default: the scene's own scanner. Recorded in scene.json (scanner.preset).",
    ),
    seed: int = typer.Option(1, help="Random seed; the same scene and seed give the same survey."),
    duration: Optional[float] = typer.Option(None, help="Survey length in seconds (the plot grows to fit)."),
    overwrite: bool = typer.Option(False, help="Replace a non-empty output folder as a whole."),
):
    """Simulate an MLS forest survey with known truth.

    Writes survey.laz (LAS 1.4, EPSG:3067), trajectory.csv (the GNSS-IMU solution, with drift), the
    same solution as an Applanix pair trajectory_sbet.out + smrmsg.out (latitude, longitude, ellipsoidal
    height through pyproj; the 1-sigma at 10 Hz), truth_trajectory.csv, reference_stems.csv and scene.json.

    Example: forestslam simulate out/dense --scene dense_spruce --seed 3 --duration 300 --scanner tilted_profiler
    """
    from ..simulate import load_scene, save_survey, simulate_survey, with_scanner
    from ..simulate.survey import scene_for_duration

    scene_cfg = load_scene(scene)
    if scanner is not None:
        scene_cfg = with_scanner(scene_cfg, scanner)
    if duration is not None:
        scene_for_duration(scene_cfg, duration)  # a duration the scene cannot fit fails before any folder exists
    check_output_target(outdir, overwrite=overwrite)  # refused now, not after minutes of scanning
    shown = StagedProgress({"scan": Stage(f"scanning {scene_cfg.name}", "s of survey")})
    try:
        survey = simulate_survey(
            scene_cfg, seed, duration_s=duration, progress=lambda done, total: shown("scan", round(done, 1), total)
        )
    finally:
        shown.close()
    with whole_or_absent(outdir, overwrite=overwrite) as staging:
        save_survey(staging, survey)
    _state["finished"] = f"{outdir} had been written completely before it"
    s = survey.summary
    typer.echo(
        f"{scene_cfg.name} (seed {seed}, scanner {scene_cfg.scanner.preset or 'of the scene'}): "
        f"{s['points']:,} points, {s['duration_s']:.0f} s, {s['poses']:,} poses, {s['stems']} stems "
        f"({s['stems_dbh_ge_10cm']} with DBH >= 10 cm)"
    )
    typer.echo(
        f"  horizontal GNSS-IMU error: mean {s['horizontal_error_m']['mean']:.3f} m, "
        f"max {s['horizontal_error_m']['max']:.3f} m; median double-stem offset "
        f"{s['median_double_stem_offset_m'] if s['median_double_stem_offset_m'] is not None else 'n/a'} m "
        f"over {s['trees_seen_on_2plus_passes']} trees seen on 2+ passes"
    )
    typer.echo(f"  generated in {s['generation_time_s']:.1f} s -> {outdir}")


@app.command(epilog=EXIT_CODES)
def scenes():
    """List the shipped simulator scenes."""
    from ..simulate import load_scene, scene_names

    for name in scene_names():
        typer.echo(f"{name:14s} {load_scene(name).description}")


@app.command(epilog=EXIT_CODES)
def summary(
    survey: Path = typer.Argument(..., help="LAS/LAZ survey file."),
    trajectory: Optional[Path] = typer.Option(
        None,
        "--trajectory",
        "-t",
        help="Trajectory CSV or TUM file; without it the cloud alone is described and checked.",
    ),
    out: Optional[Path] = typer.Option(None, help="Folder for summary.json (created)."),
    config: Optional[Path] = typer.Option(None, help="Config TOML (default: built-in defaults)."),
    overwrite: bool = typer.Option(False, help="Replace an existing summary.json."),
):
    """Check a survey (and its trajectory) as `correct` would before its long stages; print what they hold.

    Example: forestslam summary survey.laz --trajectory trajectory.csv --out reports/demo

    Example: forestslam summary survey.laz
    """
    from ..config import load_config
    from ..summary import survey_summary

    cfg = load_config(config)
    result = survey_summary(survey, trajectory, cfg)
    for line in result["text"]:
        typer.echo(line)
    if out is not None:
        from ..io.jsonio import write_json

        target = out / "summary.json"
        if out.exists() and not out.is_dir():
            raise OutputError(f"output {out} exists and is not a folder")
        if target.exists() and not overwrite:
            raise OutputError(f"{target} exists; pass --overwrite to replace it")
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"cannot create output folder {out}: {exc.strerror}") from None
        write_json(target, {k: v for k, v in result.items() if k != "text"})
        typer.echo(f"summary written to {out / 'summary.json'}")


@app.command(epilog=EXIT_CODES)
def stems(
    cloud: Path = typer.Argument(..., help="LAS/LAZ point cloud."),
    out: Path = typer.Option(..., "--out", "-o", help="Stem table to write (CSV: id,x,y,z,dbh,...)."),
    geojson: Optional[Path] = typer.Option(None, help="Also write the stems as GeoJSON points (cloud's CRS)."),
    config: Optional[Path] = typer.Option(None, help="Config TOML (default: built-in defaults)."),
    overwrite: bool = typer.Option(False, help="Replace existing output files."),
):
    """Find the stems in a cloud and measure their DBH at 1.3 m above ground.

    Streams the cloud twice (ground, then slices), so clouds larger than memory work. The table holds
    world coordinates of each stem centre at breast height, DBH in metres, arc coverage, fit RMSE,
    the time span of its points and quality flags.

    Example: forestslam stems survey.laz --out stems.csv --geojson stems.geojson
    """
    import numpy as np

    from .. import api
    from ..config import load_config
    from ..frontend.quality import QUALITY_FLAGS
    from ..io.geojson import epsg_from_wkt
    from ..io.las_header import read_las_info

    cfg = load_config(config)
    progress = StagedProgress(
        {"ground": Stage("ground (pass 1/2)"), "slices": Stage("slices (pass 2/2)"), "stems": Stage("stems", "steps")}
    )
    try:
        found = api.detect_stems(cloud, cfg, out=out, geojson=geojson, progress=progress, overwrite=overwrite)
    finally:
        progress.close()
    if geojson is not None and epsg_from_wkt(read_las_info(cloud).crs_wkt) is None:
        typer.echo(f"  note: {cloud.name} names no EPSG code; {geojson.name} carries no CRS")
    if len(found):
        d_cm = 100 * found.dbh_m
        typer.echo(
            f"{cloud.name}: {len(found)} stems, DBH {d_cm.min():.1f}-{d_cm.max():.1f} cm "
            f"(median {np.median(d_cm):.1f} cm), median arc {100 * np.median(found.arc_fraction):.0f} %"
        )
        flagged = {name: int(np.count_nonzero(found.quality & bit)) for bit, name in QUALITY_FLAGS.items()}
        notes = ", ".join(f"{n} {name.replace('_', ' ')}" for name, n in flagged.items() if n)
        if notes:
            typer.echo(f"  flags: {notes}")
    else:
        typer.echo(
            f"{cloud.name}: no stems found (DBH >= {100 * cfg.stems.min_diameter_m:.0f} cm, "
            f"arc >= {100 * cfg.stems.min_arc_fraction:.0f} %)"
        )
    typer.echo(f"  stem table written to {out}" + (f", GeoJSON to {geojson}" if geojson else ""))


@app.command(epilog=EXIT_CODES)
def correct(
    survey: Path = typer.Argument(..., help="LAS/LAZ survey georeferenced with the trajectory."),
    trajectory: Path = typer.Option(
        ..., "--trajectory", "-t", help="GNSS-IMU trajectory: CSV, TUM, or an Applanix SBET (*.out)."
    ),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (created; must be empty unless --overwrite)."),
    config: Optional[Path] = typer.Option(None, help="Config TOML (default: built-in defaults)."),
    overwrite: bool = typer.Option(False, help="Replace a non-empty output folder as a whole."),
    reference: Optional[Path] = typer.Option(
        None,
        "--reference",
        help="Reference stems (CSV id,x,y,dbh[,z]) to "
        "measure the stem map against; adds report.html and the accuracy "
        "section of report.json.",
    ),
    truth_trajectory: Optional[Path] = typer.Option(
        None,
        "--truth-trajectory",
        help="True trajectory (same format and time base as --trajectory) to measure trajectory errors.",
    ),
    control: Optional[Path] = typer.Option(
        None,
        "--control",
        help="Control stems surveyed independently (CSV "
        "id,x,y,dbh[,z][,sigma_xy], world metres at 1.3 m, the cloud's CRS): "
        "tied to the corrected stems, they hold the stand's absolute position.",
    ),
    smrmsg: Optional[Path] = typer.Option(
        None, "--smrmsg", help="With an Applanix SBET trajectory (*.out): its smrmsg accuracy file (the 1-sigma)."
    ),
    crs: Optional[str] = typer.Option(
        None, "--crs", help="With an SBET: the map CRS when the cloud names none, e.g. EPSG:3067."
    ),
    geoid_offset_m: Optional[float] = typer.Option(
        None,
        "--geoid-offset-m",
        help="With an SBET: geoid height N, z = ellipsoidal height - N (e.g. N2000); 0 if the cloud's heights "
        "are ellipsoidal too. Not given: z = h, and a warning when the sensor then sits far above the ground.",
    ),
    trajectory_format: Optional[List[str]] = typer.Option(
        None,
        "--trajectory-format",
        help="Also write the corrected trajectory as kitti (OUT/trajectory_corrected_kitti.txt and "
        "_kitti_times.txt) or sbet (OUT/trajectory_corrected_sbet.out; needs the cloud's CRS or --crs); "
        "repeat for both. csv and tum are always written, and sbet whenever the input is an SBET.",
    ),
):
    """Correct the trajectory with the stems as landmarks and reproject the cloud.

    Writes OUT/corrected.laz (identical to the input but for x, y, z), OUT/trajectory_corrected.csv
    and .tum (the input's timestamps; with an SBET input also OUT/trajectory_corrected_sbet.out),
    OUT/stems.csv (stems in the corrected cloud, at 1.3 m), OUT/stems_input.csv (stems in the input cloud),
    OUT/report_data.npz (double stems' slice points, for the report),
    OUT/report.json (what was done: observations, associations, rounds, errors, timings) and
    OUT/config.toml. With --reference or --truth-trajectory also the accuracy report (see
    `forestslam report`). The reference and the truth are checked before the correction starts.
    With --control, stems whose positions were surveyed (total station, open-sky GNSS) are tied to
    the corrected stand where each matches one stem; a few spread over the stand remove the offset
    that stems alone cannot see (report.json: `control`). Keep them out of --reference.

    Example: forestslam correct survey.laz --trajectory trajectory.csv --out corrected/ --reference reference_stems.csv
    Example: forestslam correct survey.laz -t trajectory.csv -o corrected/ --control control_stems.csv

    Example: forestslam correct survey.laz -t trajectory_sbet.out --smrmsg smrmsg.out -o corrected/

    Example: forestslam correct survey.laz -t trajectory.csv -o corrected/ --trajectory-format kitti
    """
    from .. import api
    from ..config import load_config

    cfg = load_config(config)
    progress = StagedProgress(
        {
            "ground": Stage("ground (pass 1/3)"),
            "slices": Stage("slices (pass 2/3)"),
            "stems": Stage("stems and observations", "steps"),
            "optimize": Stage("pose graph", "rounds"),
            "reproject": Stage("reproject (pass 3/3)"),
            "report": Stage("accuracy report", "steps"),
        }
    )
    try:
        result = api.correct(
            survey,
            trajectory,
            out,
            cfg,
            progress=progress,
            control_path=control,
            reference=reference,
            truth_trajectory=truth_trajectory,
            overwrite=overwrite,
            smrmsg_path=smrmsg,
            crs=crs,
            geoid_offset_m=geoid_offset_m,
            trajectory_format=trajectory_format,
        )
    finally:
        progress.close()
    _state["finished"] = f"{out} had been written completely before it"
    for line in result.summary().lines(survey.name, out):
        typer.echo(line)
    if result.accuracy is not None:
        for line in result.accuracy.summary_lines():
            typer.echo(line)


def _dask_quiet_from_now() -> None:
    """Past the batch, Dask's INFO lines stay out (unless --verbose): a local cluster on a busy machine can
    still be closing its workers in a thread ("Nanny at ... closed."), after the closing message otherwise."""
    if not _state["verbose"]:
        logging.getLogger("distributed").setLevel(logging.WARNING)


def _metres(text: str, option: str) -> tuple[float, ...]:
    """'0.1,0.2,0.3' → (0.1, 0.2, 0.3); a ConfigError naming the option otherwise."""
    from ..errors import ConfigError

    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ConfigError(
            f"{option} takes comma-separated diameters in metres, e.g. 0.1,0.2,0.3,0.4; got {text!r}"
        ) from None


@app.command(epilog=EXIT_CODES)
def report(
    folder: Path = typer.Argument(..., help="Output folder of `forestslam correct`."),
    reference: Optional[Path] = typer.Option(
        None, "--reference", help="Reference stems (CSV id,x,y,dbh[,z], world metres, DBH in metres)."
    ),
    truth_trajectory: Optional[Path] = typer.Option(
        None, "--truth-trajectory", help="True trajectory (same format and time base as the input trajectory)."
    ),
    trajectory: Optional[Path] = typer.Option(
        None, "--trajectory", "-t", help="Input trajectory (default: the path FOLDER/report.json records)."
    ),
    gate_m: float = typer.Option(0.5, "--gate-m", help="Largest distance of a detected–reference stem pair (m)."),
    detection_limit_m: float = typer.Option(
        0.10, "--detection-limit-m", help="Reference stems thinner than this DBH (m) are left out of completeness."
    ),
    dbh_classes_m: str = typer.Option(
        "0.1,0.2,0.3,0.4",
        "--dbh-classes-m",
        help="Lower edges of the DBH classes (m), comma-separated; the last class is open.",
    ),
    arrow_scale: Optional[float] = typer.Option(
        None,
        "--arrow-scale",
        help="Exaggeration of the stem-map arrows (default: chosen from the errors and the stem spacing).",
    ),
):
    """Build the accuracy report of a correction from its output folder.

    Writes FOLDER/report.html (one self-contained page: tables, figures, parameters, software
    versions, warnings) and the `accuracy` section of FOLDER/report.json; with --reference also
    stems.csv / stems_input.csv with the columns ref_id, dx, dy, error_m, dbh_error_m, and
    stems.geojson. Stems are matched one-to-one to the reference within the gate; completeness,
    correctness, position and DBH errors before and after, overall and per DBH class; with a truth
    trajectory the trajectory errors before and after, overall and in the stand.

    Example: forestslam report corrected/ --reference reference_stems.csv --truth-trajectory truth_trajectory.csv
    """
    from ..report import ReportParams, accuracy_report

    params = ReportParams(
        gate_m=gate_m,
        detection_limit_m=detection_limit_m,
        dbh_class_edges_m=_metres(dbh_classes_m, "--dbh-classes-m"),
        arrow_scale=arrow_scale,
    )
    shown = StagedProgress({"report": Stage("accuracy report", "steps")})
    try:
        result = accuracy_report(
            folder,
            reference=reference,
            truth_trajectory=truth_trajectory,
            trajectory=trajectory,
            params=params,
            progress=lambda done, total: shown("report", done, total),
        )
    finally:
        shown.close()
    typer.echo(f"{folder}: accuracy report rebuilt")
    for line in result.summary_lines():
        typer.echo(line)


@app.command(epilog=EXIT_CODES)
def batch(
    manifest: Path = typer.Argument(
        ...,
        help="CSV manifest (header "
        "name,survey,trajectory[,config][,reference][,control]; "
        "paths relative to it) or a folder of survey folders.",
    ),
    out: Path = typer.Option(
        ...,
        "--out",
        "-o",
        help="Output folder: one subfolder per survey, plus batch_summary.csv and batch_summary.json.",
    ),
    config: Optional[Path] = typer.Option(
        None,
        help="Config TOML for every survey (a manifest's config column "
        "replaces it for its row; default: built-in defaults).",
    ),
    scheduler: Optional[str] = typer.Option(
        None, help="Address of a running Dask scheduler, e.g. tcp://10.0.0.5:8786 (default: a local cluster)."
    ),
    workers: Optional[int] = typer.Option(
        None, min=1, help="Worker processes of the local cluster (default 1: one survey at a time, with all the cores)."
    ),
    overwrite: bool = typer.Option(False, help="Replace the results of an earlier batch in --out."),
    resume: bool = typer.Option(
        False,
        help="Go on where an earlier run of this batch stopped: surveys it finished "
        "(OUT/NAME/batch_row.json) are skipped and reported again.",
    ),
):
    """Correct many surveys as tasks on Dask; a failing survey does not stop the others.

    Each survey is corrected as by `forestslam correct` into OUT/NAME/. A folder manifest takes every
    subfolder holding one *.laz/*.las and its trajectory.csv (or its only other *.csv/*.txt). The table at
    the end gives per survey its status, stems, landmarks, observations used, correction and time.

    A survey with nothing to correct is reported, not failed: the batch exits 0 unless some survey failed (4).
    Interrupted, it writes the summary of what finished (the rest "interrupted"); --resume goes on from there.

    Example: forestslam batch campaign/manifest.csv --out campaign/corrected --workers 2

    Example: forestslam batch campaign/manifest.csv --out campaign/corrected --resume
    """
    from ..batch import read_manifest, run_batch
    from ..config import load_config
    from ..errors import BatchFailedError

    cfg = load_config(config)
    jobs = read_manifest(manifest)
    typer.echo(f"{len(jobs)} surveys from {manifest} -> {out} on {scheduler or 'a local cluster'}")

    def progress(row, done: int, total: int) -> None:
        took = f" in {row.time_s:.1f} s" if row.time_s is not None else ""
        typer.echo(f"  [{done}/{total}] {row.name}: {row.status}{took}")

    try:
        summary = run_batch(
            jobs, out, cfg, scheduler=scheduler, workers=workers, overwrite=overwrite, resume=resume, progress=progress
        )
    except KeyboardInterrupt:
        if (out / "batch_summary.csv").is_file():
            _state["finished"] = (
                f"the surveys listed 'ok' in {out / 'batch_summary.csv'} are complete, the others "
                "left no folder; run again with --resume to correct the rest"
            )
        raise
    finally:
        _dask_quiet_from_now()
    typer.echo(summary.to_text())
    typer.echo(f"summary written to {out / 'batch_summary.csv'} and {out / 'batch_summary.json'}")
    failed = [r.name for r in summary.rows if r.status == "failed"]
    if failed:
        raise BatchFailedError(
            f"{len(failed)} of {len(summary.rows)} surveys failed ({', '.join(failed)}); "
            f"their messages are in the table above and in {out / 'batch_summary.csv'}"
        )
