"""The correction, end to end, read as the method.

inputs checked → front-end (ground → slices → stems and observations) → back-end (associate →
optimise → re-associate with tighter gates; given control stems, tie them in the last round) →
the cloud reprojected while the stems are refitted in it → the tables and the report.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np
from numpy.typing import NDArray

from .backend.control import control_report, control_tie
from .backend.rounds import BackEnd, run_backend
from .config import Config, config_to_dict
from .errors import NothingToCorrectError
from .frontend.refit import refit_stems, refit_stems_and_double_stems, refit_stems_near
from .frontend.run import FrontEnd
from .frontend.stems import StemFits
from .geometry.pose import Trajectory

if TYPE_CHECKING:
    from .io.sbet_trajectory import SbetOptions
    from .io.stems_table import StemTable
    from .outputs import TrajectoryExport
    from .validation import CheckedInputs

logger = logging.getLogger(__name__)

F64 = NDArray[np.float64]

#: progress(stage, done, total)
Progress = Callable[[str, float, float], None]


CONTROL_MARGIN_M = 5.0  # a control stem farther outside the cloud's extent is a wrong coordinate


@dataclass(frozen=True)
class CorrectionSummary:
    """The figures a user reads first, as the command line prints them (:meth:`lines`)."""

    points: int
    observations: int
    landmarks: int  # stems seen on 2+ passes, last round
    observations_used: int
    ambiguous: int
    rounds: int
    poses: int
    factors: int
    initial_error: float  # first round's graph error before, last round's after
    final_error: float
    constrained_fraction: float
    verdict: tuple[str, ...]  # plain-words lines (the first, the constrained share, is in the figures above)
    control: str | None  # the control stems' line, when given
    correction_mean_m: float  # horizontal
    correction_max_m: float
    stems: int  # in the corrected cloud
    total_s: float

    def lines(self, survey_name: str, out: str | Path | None) -> list[str]:
        out_lines = [
            f"{survey_name}: {self.points:,} points, {self.observations} stem observations, {self.landmarks} stems "
            f"seen on 2+ passes ({self.observations_used} observations used, {self.ambiguous} ambiguous)",
            f"  {self.rounds} rounds; graph {self.poses:,} poses, {self.factors:,} factors, error "
            f"{self.initial_error:.4g} -> {self.final_error:.4g}; {100 * self.constrained_fraction:.0f} % of the "
            "survey constrained by stems",
            *(f"  {line}" for line in self.verdict),
            *([f"  {self.control}"] if self.control else []),
            f"  horizontal correction: mean {self.correction_mean_m:.3f} m, max {self.correction_max_m:.3f} m; "
            f"{self.stems} stems in the corrected cloud",
        ]
        return out_lines + [f"  done in {self.total_s:.1f} s" + (f" -> {out}" if out is not None else "")]


@dataclass(frozen=True)
class CorrectionResult:
    """Everything a correction produced, JSON-ready through :meth:`report`."""

    input_trajectory: Trajectory
    corrected_trajectory: Trajectory
    stems: StemFits
    frontend: FrontEnd
    backend: BackEnd
    config: Config
    timings_s: dict = field(default_factory=dict)
    outputs: dict = field(default_factory=dict)
    reprojection: dict = field(default_factory=dict)
    input_checks: dict = field(default_factory=dict)
    control: dict = field(default_factory=dict)  # ties and residuals at the control stems (empty without)
    # A report.AccuracyReport when forestslam.correct was given a reference or truth (Any: the core may not
    # import report, which sits above it).
    accuracy: Any = None

    def summary(self) -> CorrectionSummary:
        be = self.backend
        last = be.rounds[-1] if be.rounds else None
        assoc = last.association if last else {}
        dh = np.hypot(*(self.corrected_trajectory.xyz_m - self.input_trajectory.xyz_m)[:, :2].T)
        obs = self.frontend.observations
        return CorrectionSummary(
            points=self.frontend.points,
            observations=0 if obs is None else len(obs),
            landmarks=int(assoc.get("landmarks", 0)),
            observations_used=int(assoc.get("used", 0)),
            ambiguous=int(assoc.get("ambiguous", 0)),
            rounds=len(be.rounds),
            poses=int(last.graph["poses"]) if last else 0,
            factors=int(last.graph["factors"]) if last else 0,
            initial_error=float(be.rounds[0].graph["initial_error"]) if last else float("nan"),
            final_error=float(last.graph["final_error"]) if last else float("nan"),
            constrained_fraction=be.constrained_fraction,
            verdict=tuple(be.verdict.get("summary", [])[1:]),
            control=(self.control or {}).get("summary"),
            correction_mean_m=float(dh.mean()),
            correction_max_m=float(dh.max()),
            stems=len(self.stems),
            total_s=float(self.timings_s.get("total", 0.0)),
        )

    def report(self) -> dict:
        be, fe = self.backend, self.frontend
        obs = fe.observations
        delta = self.corrected_trajectory.xyz_m - self.input_trajectory.xyz_m
        dh = np.hypot(delta[:, 0], delta[:, 1])
        dyaw = ((self.corrected_trajectory.rpy_deg[:, 2] - self.input_trajectory.rpy_deg[:, 2] + 180) % 360) - 180
        return {
            "input_checks": self.input_checks,
            "survey": {
                "points": fe.points,
                "dbh_slice_points": fe.dbh_slice_points,
                "correction_slice_points": fe.correction_slice_points,
                "origin_m": fe.origin_m,
            },
            "stems_detected": len(self.stems),
            "observations": {
                "total": 0 if obs is None else len(obs),
                **(be.rounds[-1].association if be.rounds else {}),
                "per_band": [] if obs is None else obs.per_band(be.landmark_of_observation >= 0),
            },
            "rounds": [dataclasses.asdict(r) for r in be.rounds],
            "motion_model": {**dataclasses.asdict(be.motion), "drift_time": dataclasses.asdict(be.drift_time)},
            "constrained_fraction": round(be.constrained_fraction, 4),
            "verdict": be.verdict,
            "control": self.control or None,
            "correction": {
                "horizontal_m": {"mean": float(dh.mean()), "p95": float(np.percentile(dh, 95)), "max": float(dh.max())},
                "vertical_m": {"mean": float(np.abs(delta[:, 2]).mean()), "max": float(np.abs(delta[:, 2]).max())},
                "heading_deg": {"mean": float(np.abs(dyaw).mean()), "max": float(np.abs(dyaw).max())},
            },
            "reprojection": self.reprojection,
            "timings_s": self.timings_s,
            "outputs": sorted(self.outputs),  # file names in the output folder
            "config": config_to_dict(self.config),
        }


def correct(
    survey_path: str | Path,
    trajectory_path: str | Path,
    out_dir: str | Path | None = None,
    config: Config | None = None,
    progress: Progress | None = None,
    control_path: str | Path | None = None,
    sbet: SbetOptions | None = None,
    trajectory_formats: tuple[str, ...] = (),
) -> CorrectionResult:
    """Correct a survey's trajectory with its stems and write the corrected cloud and tables.

    Parameters
    ----------
    survey_path : LAS/LAZ cloud georeferenced with ``trajectory_path``.
    trajectory_path : trajectory CSV or TUM file (the GNSS-IMU solution).
    out_dir : existing folder for ``corrected.laz``, ``trajectory_corrected.csv``, ``stems.csv``,
        ``report.json`` and ``config.toml``; None computes without writing.
    config : configuration; defaults when None.
    progress : optional ``progress(stage, done, total)``.
    control_path : optional control stems, surveyed independently (CSV ``id,x,y,dbh[,z][,sigma_xy]``,
        world metres at 1.3 m, same CRS as the cloud): where they can be tied to stems of the corrected
        cloud one to one, they hold the stand's absolute position instead of the GNSS alone.
    sbet : how to read an SBET trajectory (smrmsg, CRS, geoid); an SBET is recognised without it too.
    trajectory_formats : the corrected trajectory's formats beyond csv and tum (``"kitti"``, ``"sbet"``;
        an SBET input always gets its corrected SBET), see :data:`forestslam.outputs.TRAJECTORY_FORMATS`.
    """
    from .frontend.run import run_frontend
    from .validation import validate_inputs

    cfg = config if config is not None else Config()
    clock = _Clock()
    # 0. Inputs, checked before the long stages; the output folder too (a full disk is found now).
    checked = validate_inputs(survey_path, trajectory_path, cfg, sbet)
    trajectory = checked.trajectory
    export = _trajectory_export(checked, sbet, trajectory_formats)
    if out_dir is not None:
        _check_room_for_outputs(Path(out_dir), checked.info.path, Path(trajectory_path))
    control = (
        read_control_stems(control_path, trajectory.origin_m, checked.info, cfg.control.sigma_m)
        if control_path is not None
        else None
    )
    clock.lap("validate")
    # 1-3. Front-end: DTM, slices, stems, one observation per pass and band over each stem.
    fe = run_frontend(survey_path, cfg, trajectory=trajectory, progress=progress)
    fe, left_out = _observations_to_correct(fe, checked.info, trajectory, Path(trajectory_path))
    checked = _with_notes(checked, left_out, _sbet_height_warning(checked, fe))
    obs = fe.observations
    assert obs is not None
    clock.lap("frontend")
    # 4-5. Back-end: associate, optimise, re-associate (control stems tied in the last round).
    be = run_backend(obs, trajectory, cfg, progress, tie=_control_tie(fe, trajectory, control, cfg))
    clock.lap("backend")
    # 6. The stems of the corrected cloud (its DBH slice moved with the correction, fitted again), while
    #    the cloud streams through p' = T'(t)·T(t)⁻¹·p beside them.
    stems, double_stems, reprojection = _stems_and_cloud(
        fe, trajectory, be.trajectory, cfg, survey_path, out_dir, progress, clock
    )
    control_part = (
        control_report(be.control, control.table, control.sigma_m, control.path, stems, cfg)
        if control is not None
        else {}
    )
    result = CorrectionResult(
        trajectory,
        be.trajectory,
        stems,
        fe,
        be,
        cfg,
        clock.timings,
        reprojection=reprojection,
        input_checks=checked.to_dict(),
        control=control_part,
    )
    # 7. The tables and the report.
    if out_dir is not None:
        from .outputs import write_correction_outputs

        result = write_correction_outputs(result, survey_path, trajectory_path, Path(out_dir), double_stems, export)
        clock.lap("write")
    clock.timings["total"] = clock.total()
    return result


def _trajectory_export(
    checked: "CheckedInputs", sbet: "SbetOptions | None", formats: tuple[str, ...]
) -> "TrajectoryExport":
    """The corrected trajectory's extra formats, checked before the long stages: an SBET input is written
    back as an SBET in its own frame; an SBET asked of another input needs a CRS (``--crs`` or the cloud's)."""
    from .io.sbet_trajectory import SbetOptions
    from .outputs import TrajectoryExport, trajectory_formats
    from .validation import sbet_frame

    names = trajectory_formats(formats)
    if checked.sbet is not None:
        names = tuple(dict.fromkeys((*names, "sbet")))
        return TrajectoryExport(names, checked.sbet.frame, checked.sbet.records)
    if "sbet" not in names:
        return TrajectoryExport(names)
    why = f"--trajectory-format sbet writes the corrected {checked.trajectory_path.name} in latitude and longitude"
    return TrajectoryExport(names, sbet_frame(sbet or SbetOptions(), checked.info, why))


def _sbet_height_warning(checked: "CheckedInputs", fe: FrontEnd) -> str | None:
    """The warning (logged once, and returned as a note) of an SBET read without a geoid height whose
    sensor heights do not fit the ground in the cloud: the front-end's DTM under the poses."""
    from .validation import sbet_height_note

    if checked.sbet is None or checked.sbet.heights_given:
        return None
    note = sbet_height_note(fe.ground, checked.trajectory, checked.trajectory_path.name, checked.info.path.name)
    if note is not None:
        logger.warning("%s", note)
    return note


def _with_notes(checked: "CheckedInputs", *notes: str | None) -> "CheckedInputs":
    added = tuple(note for note in notes if note is not None)
    return dataclasses.replace(checked, notes=(*checked.notes, *added)) if added else checked


def _control_tie(fe: FrontEnd, trajectory: Trajectory, control: "ControlStems | None", cfg: Config):
    """The back-end's tie to the control stems (None without), refitting the stems near them as it goes."""
    if control is None:
        return None
    return control_tie(
        lambda field, xy, reach: refit_stems_near(fe, field, xy, reach, cfg),
        trajectory,
        control.table,
        control.sigma_m,
        cfg,
    )


def _stems_and_cloud(
    fe: FrontEnd,
    source: Trajectory,
    target: Trajectory,
    cfg: Config,
    survey_path: str | Path,
    out_dir: str | Path | None,
    progress: Progress | None,
    clock: "_Clock",
):
    """(stems of the corrected cloud, the double stems measured on them or None, the reprojection's record):
    with an output folder the cloud is rewritten while a forked process refits the stems beside it."""
    if out_dir is None:
        stems, clock.timings["stems_corrected"] = _timed(refit_stems, fe, source, target, cfg)
        return stems, None, {}
    from .outputs import write_corrected_cloud

    with _beside(refit_stems_and_double_stems, fe, source, target, cfg) as refit:
        reprojection = write_corrected_cloud(
            survey_path, Path(out_dir), source, target, cfg.io.chunk_points, progress, fe.points
        )
        (stems, double_stems), clock.timings["stems_corrected"] = refit()
    return stems, double_stems, reprojection


class _Clock:
    """Seconds per stage: each :meth:`lap` since the previous one (``frontend`` counted from the start, as
    report.json has always given it)."""

    def __init__(self) -> None:
        self.start = self.last = time.perf_counter()
        self.timings: dict[str, float] = {}

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.timings[stage] = now - (self.start if stage == "frontend" else self.last)
        self.last = now

    def total(self) -> float:
        return time.perf_counter() - self.start


def _check_room_for_outputs(out_dir: Path, survey: Path, trajectory: Path) -> None:
    """The corrected cloud is about the input's size: a folder that cannot hold it is refused now."""
    from .io.atomic import check_output_folder

    needed = int(1.05 * survey.stat().st_size + 2 * trajectory.stat().st_size) + (10 << 20)
    check_output_folder(out_dir, needed_bytes=needed)


def _observations_to_correct(
    fe: FrontEnd, info, trajectory: Trajectory, trajectory_path: Path
) -> tuple[FrontEnd, str | None]:
    """The front-end with only the observations the trajectory spans (those outside it stay where they
    are, like their points), and a note counting the others; refused when none is left."""
    from .io.timebase import check_time_overlap

    obs = fe.observations
    if obs is None or len(obs) == 0:
        raise NothingToCorrectError(f"no stem observations were found in {info.path.name}: nothing to correct")
    check_time_overlap(
        (float(obs.t_start_s.min()), float(obs.t_end_s.max())),
        trajectory.span_s,
        cloud_time_type=info.gps_time_type,
        cloud_name=info.path.name,
        trajectory_name=trajectory_path.name,
    )
    t0, t1 = trajectory.span_s
    inside = (obs.t_start_s >= t0) & (obs.t_end_s <= t1)
    if inside.all():
        return fe, None
    if not inside.any():
        raise NothingToCorrectError(
            f"none of the {len(obs)} stem observations of {info.path.name} lies within the "
            f"trajectory span {t0:.3f}-{t1:.3f} s: nothing to correct"
        )
    note = (
        f"{info.path.name}: {int((~inside).sum())} of {len(obs)} stem observations lie (partly) outside the "
        f"trajectory span {t0:.3f}-{t1:.3f} s and were left out; the overlapping part is corrected"
    )
    logger.warning("%s", note)
    return dataclasses.replace(fe, observations=obs.subset(inside)), note


@dataclass(frozen=True)
class ControlStems:
    """Control stems as read and checked: the table (around the survey's origin), each stem's horizontal
    1-σ, and the file."""

    table: "StemTable"
    sigma_m: F64
    path: Path


def read_control_stems(path: str | Path, origin_m: F64, info, default_sigma_m: float) -> ControlStems:
    """Read control stems around ``origin_m`` and check them before the long stages: every row (as a
    reference table, plus a numeric positive ``sigma_xy`` where given) and every stem within
    CONTROL_MARGIN_M of the cloud's extent (farther is a wrong coordinate or CRS).

    Each stem's horizontal 1-σ is its ``sigma_xy``, else ``default_sigma_m``."""
    from .io.stems_table import check_stems_in_extent, read_reference_stems, stem_sigmas

    table = read_reference_stems(path, origin_m=origin_m)
    check_stems_in_extent(
        table, path, info.mins[:2], info.maxs[:2], margin_m=CONTROL_MARGIN_M, what=f"the extent of {info.path.name}"
    )
    return ControlStems(table, stem_sigmas(table, path, default_sigma_m), Path(path))


def _timed(fn: Callable, *args):
    """(fn(*args), seconds it took)."""
    start = time.perf_counter()
    value = fn(*args)
    return value, time.perf_counter() - start


@contextmanager
def _beside(fn: Callable, *args):
    """Run ``fn(*args)`` in a forked process while the caller goes on; yields a call that waits for it and
    returns (value, seconds). lazrs holds the GIL while it (de)compresses, so a thread could not run beside
    a LAZ rewrite (30 M points: refit + rewrite 19.9 s in turn, 17.1 s side by side). Where fork is not
    available, or this process may not have children (a Dask worker is a daemon), the call simply runs
    ``fn`` then. The process is killed if the caller fails first."""
    import multiprocessing as mp

    if "fork" not in mp.get_all_start_methods() or mp.current_process().daemon:
        yield lambda: _timed(fn, *args)
        return
    ctx = mp.get_context("fork")
    receive, send = ctx.Pipe(duplex=False)

    def child() -> None:
        logging.disable(logging.CRITICAL)  # a handler's lock may have been held by another thread at fork
        try:
            send.send(("ok", _timed(fn, *args)))
        except BaseException as exc:  # noqa: BLE001 - handed to the parent as it is
            send.send(("error", exc))

    process = ctx.Process(target=child, daemon=True)
    process.start()
    send.close()

    def wait():
        try:
            kind, payload = receive.recv()
        except EOFError:
            raise RuntimeError(
                f"the stem refit process ended without a result (exit code {process.exitcode})"
            ) from None
        process.join()
        if kind == "error":
            raise payload
        return payload

    try:
        yield wait
    finally:
        receive.close()
        if process.is_alive():
            process.kill()
            process.join()
