"""Bad field data through the command line: the documented exit code, one message naming the problem, no
traceback, every input byte-identical afterwards and no finished-looking output.

The table ``CASES`` holds one row per fault a surveyor meets at the end of a long day (a truncated LAZ, a
trajectory in another time base, a missing column, a full disk ...). Each row builds its inputs from a
small simulated survey, runs ``forestslam correct`` through :func:`forestslam.cli.main` and checks the
same five things. Rows marked ``validated=True`` are caught only by
:func:`forestslam.validation.validate_inputs` (phase 0 of ``correct``); the others by readers and
checks that ran before it existed.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import importlib.util
import io
import json
import os
import shutil
import signal
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from forestslam.cli import main
from forestslam.errors import InputFormatError, OutputError, TimeBaseError
from forestslam.geometry.pose import Trajectory
from forestslam.io import las_write, survey_scan
from forestslam.io.las_header import read_las_info
from forestslam.io.las_read import read_points
from forestslam.io.las_write import rewrite_xyz, write_points
from forestslam.io.sbet import SBET_FIELDS, SmrmsgRecords, read_sbet, read_smrmsg, write_smrmsg
from forestslam.io.timebase import ADJUSTED_STANDARD_OFFSET_S, SECONDS_PER_WEEK
from forestslam.io.trajectory import write_trajectory
from forestslam.outputs import OUTPUT_FILES
from forestslam.validation import validate_inputs

# --- surveys and builders ------------------------------------------------------------------------------
# Two lanes over a 12 x 12 m plot: ~270 000 points, 66 s, stems seen on both passes (seconds to simulate).
REVISIT_SCENE = """
name = "bad_inputs_revisit"
[plot]
size_x_m = 12.0
size_y_m = 12.0
[terrain]
slope_deg = 3.0
relief_m = 0.3
[stand]
density_per_ha = 600.0
species = ["pine", "birch"]
species_weights = [0.85, 0.15]
shrubs_per_ha = 400.0
[platform]
lane_count = 2
road_length_m = 4.0
[scanner]
angular_step_deg = 1.5
max_range_m = 20.0
[gnss]
canopy_sigma_xy_m = 0.4
degrade_s = 5.0
"""
# One lane: every stem is seen on one pass only.
SINGLE_PASS_SCENE = """
name = "bad_inputs_single_pass"
[plot]
size_x_m = 12.0
size_y_m = 10.0
[platform]
lane_count = 1
road_length_m = 4.0
[scanner]
angular_step_deg = 2.0
max_range_m = 20.0
"""
# One association round, streamed in 10 000-point chunks: a full correction in a few seconds.
FAST_CONFIG = """
[io]
chunk_points = 10000
[association]
gates_m = [0.8]
kernels_m = [0.5]
"""
ORIGIN_M = np.array([385_000.0, 6_790_000.0, 100.0])
T0_S = 4.62e8  # adjusted standard GPS time, 2024
FINISHED_LOOKING = {"corrected.laz", "report.json", *OUTPUT_FILES}


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def simulate(root: Path, name: str, scene_text: str, seed: int) -> Path:
    scene = root / f"{name}.toml"
    scene.write_text(scene_text)
    assert main(["simulate", str(root / name), "--scene", str(scene), "--seed", str(seed)]) == 0
    return root / name


@dataclass(frozen=True)
class Surveys:
    """The module's shared, never modified inputs."""

    root: Path
    revisit: Path  # folder with survey.laz, trajectory.csv (stems seen on two passes)
    single_pass: Path
    ground_laz: Path  # a flat ground-only cloud ...
    ground_csv: Path  # ... and its straight trajectory
    fast_config: Path

    @property
    def laz(self) -> Path:
        return self.revisit / "survey.laz"

    @property
    def csv(self) -> Path:
        return self.revisit / "trajectory.csv"

    @property
    def sbet(self) -> Path:  # the same solution as an Applanix SBET, and its smrmsg (forestslam simulate)
        return self.revisit / "trajectory_sbet.out"

    @property
    def smrmsg(self) -> Path:
        return self.revisit / "smrmsg.out"

    def csv_lines(self) -> list[str]:
        return self.csv.read_text().splitlines()


def ground_only(root: Path) -> tuple[Path, Path]:
    """A 30 s straight drive at 1 m/s over flat ground: 60 000 ground points and no stem."""
    rng = np.random.default_rng(3)
    t = T0_S + np.arange(0.0, 30.0, 0.02)
    xyz = np.column_stack([t - T0_S, np.zeros_like(t), np.full_like(t, 2.0)])
    trajectory = Trajectory.from_rpy(t, xyz, np.zeros((t.size, 3)), origin_m=ORIGIN_M)
    csv = write_trajectory(root / "ground_trajectory.csv", trajectory)
    n = 60_000
    pt = np.sort(rng.uniform(t[0], t[-1], n))
    points = (
        np.column_stack([pt - T0_S + rng.uniform(-8, 8, n), rng.uniform(-8, 8, n), rng.normal(0.0, 0.01, n)]) + ORIGIN_M
    )
    laz = root / "ground.laz"
    write_points(laz, points, gps_time_s=pt)
    return laz, csv


@contextlib.contextmanager
def _exclusive(lock_path: Path):
    """Hold an exclusive lock on ``lock_path`` (POSIX); without fcntl, no lock is needed: see _shared_root."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows: every worker builds its own copy
        yield
        return
    with open(lock_path, "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _shared_root(tmp_path_factory) -> Path:
    """A folder every pytest-xdist worker of this run sees (the inputs are read-only, so one copy serves all).

    Without fcntl there is no lock, so each worker keeps its own copy.
    """
    base = tmp_path_factory.getbasetemp()
    shared = os.environ.get("PYTEST_XDIST_WORKER") and importlib.util.find_spec("fcntl") is not None
    return (base.parent if shared else base) / "bad_inputs"


@pytest.fixture(scope="module")
def surveys(tmp_path_factory) -> Surveys:
    root = _shared_root(tmp_path_factory)
    root.mkdir(exist_ok=True)
    with _exclusive(root.parent / "bad_inputs.lock"):
        if not (root / "complete").exists():
            simulate(root, "revisit", REVISIT_SCENE, seed=7)
            simulate(root, "single_pass", SINGLE_PASS_SCENE, seed=3)
            ground_only(root)
            (root / "fast.toml").write_text(FAST_CONFIG)
            (root / "complete").write_text("")
    s = Surveys(
        root,
        root / "revisit",
        root / "single_pass",
        root / "ground.laz",
        root / "ground_trajectory.csv",
        root / "fast.toml",
    )
    summary = json.loads((s.single_pass / "scene.json").read_text())["summary"]
    assert summary["trees_seen_on_2plus_passes"] == 0, "the single-pass scene must never revisit a stem"
    assert json.loads((s.revisit / "scene.json").read_text())["summary"]["trees_seen_on_2plus_passes"] >= 2
    return s


# --- one row of the table: the inputs a case runs on ---------------------------------------------------
@dataclass(frozen=True)
class Inputs:
    survey: Path
    trajectory: Path
    out: Path
    config: Path | None = None
    extra: tuple[str, ...] = ()
    keep: tuple[Path, ...] = ()  # further files that must stay byte-identical

    def argv(self) -> list[str]:
        argv = ["correct", str(self.survey), "--trajectory", str(self.trajectory), "--out", str(self.out)]
        return argv + (["--config", str(self.config)] if self.config else []) + list(self.extra)

    def files(self) -> list[Path]:
        return [p for p in (self.survey, self.trajectory, self.config, *self.keep) if p is not None and p.is_file()]


@dataclass(frozen=True)
class Case:
    id: str
    build: Callable[[Path, Surveys], Inputs]
    code: int
    words: tuple[str, ...]  # every one must appear in the message
    validated: bool = False  # caught only by validate_inputs (phase 0 of correct)


def _good(tmp: Path, s: Surveys, **kw) -> Inputs:
    return Inputs(kw.pop("survey", s.laz), kw.pop("trajectory", s.csv), kw.pop("out", tmp / "out"), **kw)


def _edited_csv(tmp: Path, s: Surveys, name: str, edit: Callable[[list[str]], list[str]]) -> Inputs:
    path = tmp / name
    path.write_text("\n".join(edit(s.csv_lines())) + "\n")
    return _good(tmp, s, trajectory=path)


def _swap_rows(lines: list[str]) -> list[str]:  # data rows on file lines 101 and 102 change places
    lines[100], lines[101] = lines[101], lines[100]
    return lines


def _duplicate_row(lines: list[str]) -> list[str]:  # file line 50 appears twice (lines 50 and 51)
    return lines[:50] + [lines[49]] + lines[50:]


def _nan_row(lines: list[str]) -> list[str]:  # file line 40, column z
    fields = lines[39].split(",")
    fields[3] = "nan"
    lines[39] = ",".join(fields)
    return lines


def _drop_column(name: str) -> Callable[[list[str]], list[str]]:
    def edit(lines: list[str]) -> list[str]:
        j = lines[0].split(",").index(name)
        return [",".join(f for k, f in enumerate(line.split(",")) if k != j) for line in lines]

    return edit


def _shift_times(shift: Callable[[float], float]) -> Callable[[list[str]], list[str]]:
    def edit(lines: list[str]) -> list[str]:
        out = lines[:1]
        for line in lines[1:]:
            t, rest = line.split(",", 1)
            out.append(f"{shift(float(t)):.6f},{rest}")
        return out

    return edit


def _to_week_seconds(t_s: float) -> float:
    week = int((t_s + ADJUSTED_STANDARD_OFFSET_S) // SECONDS_PER_WEEK)
    return t_s - (week * SECONDS_PER_WEEK - ADJUSTED_STANDARD_OFFSET_S)


def _truncated_laz(tmp: Path, s: Surveys) -> Inputs:
    cut = tmp / "survey_cut.laz"
    data = s.laz.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    return _good(tmp, s, survey=cut)


def _las_without_time(point_format: int) -> Callable[[Path, Surveys], Inputs]:
    def build(tmp: Path, s: Surveys) -> Inputs:
        path = tmp / f"no_time_pf{point_format}.las"
        xyz = ORIGIN_M + np.random.default_rng(0).uniform(0, 10, (500, 3))
        write_points(path, xyz, gps_time_s=None, point_format_id=point_format, version="1.2")
        return _good(tmp, s, survey=path)

    return build


def _empty_cloud(tmp: Path, s: Surveys) -> Inputs:
    path = tmp / "empty.laz"
    write_points(path, np.empty((0, 3)), gps_time_s=np.empty(0))
    return _good(tmp, s, survey=path)


def _nan_gps_time(tmp: Path, s: Surveys) -> Inputs:
    path = tmp / "nan_times.laz"
    rng = np.random.default_rng(1)
    t = T0_S + 60.0 * np.sort(rng.uniform(0, 1, 2_000))
    t[1234] = np.nan
    write_points(path, ORIGIN_M + rng.uniform(0, 10, (t.size, 3)), gps_time_s=t)
    return _good(tmp, s, survey=path)


def _nan_header_bounds(tmp: Path, s: Surveys) -> Inputs:
    path = tmp / "nan_bounds.laz"
    data = bytearray(s.laz.read_bytes())
    struct.pack_into("<d", data, 187, float("nan"))  # LAS header: min x is the double at byte 187
    path.write_bytes(bytes(data))
    return _good(tmp, s, survey=path)


def _trajectory_in_degrees(tmp: Path, s: Surveys) -> Inputs:
    # The right times, but positions in geographic degrees (the export forgot the projection).
    lines = s.csv_lines()
    out = lines[:1]
    for line in lines[1:]:
        f = line.split(",")
        f[1], f[2] = f"{24.9 + float(f[1]) * 1e-5:.9f}", f"{61.2 + float(f[2]) * 1e-5 - 67.9:.9f}"
        out.append(",".join(f))
    path = tmp / "degrees.csv"
    path.write_text("\n".join(out) + "\n")
    return _good(tmp, s, trajectory=path)


def _trajectory_500_m_off(tmp: Path, s: Surveys) -> Inputs:
    # The right times and CRS, but every position 500 m east (a false easting or offset applied twice).
    lines = s.csv_lines()
    out = lines[:1]
    for line in lines[1:]:
        f = line.split(",")
        f[1] = f"{float(f[1]) + 500.0:.6f}"
        out.append(",".join(f))
    path = tmp / "shifted.csv"
    path.write_text("\n".join(out) + "\n")
    return _good(tmp, s, trajectory=path)


def _tum_with_bad_quaternion(tmp: Path, s: Surveys) -> Inputs:
    path = tmp / "traj.tum"
    path.write_text(
        "# timestamp tx ty tz qx qy qz qw\n"
        f"{T0_S:.6f} 385000 6790000 100 0 0 0 1\n"
        f"{T0_S + 1:.6f} 385001 6790000 100 0 0 0.5 0.5\n"
    )
    return _good(tmp, s, trajectory=path)


def _sbet_inputs(tmp: Path, s: Surveys, sbet: Path | None = None, smrmsg: Path | None = None, *extra: str) -> Inputs:
    """The revisit survey with an SBET pair (by default its own); the smrmsg given with --smrmsg and kept."""
    smrmsg = smrmsg or s.smrmsg
    return _good(tmp, s, trajectory=sbet or s.sbet, extra=("--smrmsg", str(smrmsg), *extra), keep=(smrmsg,))


def _truncated_sbet(tmp: Path, s: Surveys) -> Inputs:
    # A copy cut short: 1 000 whole records and 100 bytes of the next.
    cut = tmp / "trajectory_sbet_cut.out"
    cut.write_bytes(s.sbet.read_bytes()[: 1000 * 136 + 100])
    return _sbet_inputs(tmp, s, cut)


def _smrmsg_of_another_run(tmp: Path, s: Surveys) -> Inputs:
    # The accuracy file of the next week's run (or another time base): every time a week later.
    given = read_smrmsg(s.smrmsg)
    other = SmrmsgRecords.from_array(given.as_array() + np.r_[SECONDS_PER_WEEK, np.zeros(9)])
    return _sbet_inputs(tmp, s, None, write_smrmsg(tmp / "smrmsg_other_run.out", other))


def _sbet_in_degrees(tmp: Path, s: Surveys) -> Inputs:
    # Latitude and longitude written in degrees by an export that forgot the radians.
    values = read_sbet(s.sbet).as_array()
    for name in ("latitude_rad", "longitude_rad"):
        values[:, SBET_FIELDS.index(name)] = np.degrees(values[:, SBET_FIELDS.index(name)])
    path = tmp / "trajectory_sbet_degrees.out"
    values.astype("<f8").tofile(path)
    return _sbet_inputs(tmp, s, path)


def _sbet_in_a_foreign_crs(tmp: Path, s: Surveys) -> Inputs:
    # --crs names the neighbour's national grid (SWEREF 99 TM): the SBET lands 644 km from the cloud.
    return _sbet_inputs(tmp, s, None, None, "--crs", "EPSG:3006")


def _smrmsg_beside_a_csv(tmp: Path, s: Surveys) -> Inputs:
    return _good(tmp, s, extra=("--smrmsg", str(s.smrmsg)), keep=(s.smrmsg,))


def _sbet_beside_a_cloud_without_crs(tmp: Path, s: Surveys) -> Inputs:
    return Inputs(s.ground_laz, s.sbet, tmp / "out")


def _sbet_out_without_crs(tmp: Path, s: Surveys) -> Inputs:
    # A text trajectory and --trajectory-format sbet over a cloud that names no CRS: no frame to write it in.
    return Inputs(s.ground_laz, s.ground_csv, tmp / "out", extra=("--trajectory-format", "sbet"))


def _config(text: str) -> Callable[[Path, Surveys], Inputs]:
    def build(tmp: Path, s: Surveys) -> Inputs:
        path = tmp / "cfg.toml"
        path.write_text(text)
        return _good(tmp, s, config=path)

    return build


def _output_is_input(tmp: Path, s: Surveys) -> Inputs:
    return _good(tmp, s, out=s.laz)


def _output_folder_holds_input(tmp: Path, s: Surveys) -> Inputs:
    folder = tmp / "survey_folder"
    folder.mkdir()
    laz, csv = shutil.copy(s.laz, folder), shutil.copy(s.csv, folder)
    return Inputs(Path(laz), Path(csv), folder, extra=("--overwrite",))


def _non_empty_output(tmp: Path, s: Surveys) -> Inputs:
    out = tmp / "out"
    out.mkdir()
    notes = out / "field_notes.txt"
    notes.write_text("plot 7: stems painted red\n")
    return _good(tmp, s, out=out, keep=(notes,))


def _output_under_a_file(tmp: Path, s: Surveys) -> Inputs:
    blocker = tmp / "not_a_folder"
    blocker.write_text("a file where the output folder's parent should be\n")
    return _good(tmp, s, out=blocker / "out", keep=(blocker,))


def _read_only_folder(tmp: Path, s: Surveys) -> Inputs:
    if os.geteuid() == 0:
        pytest.skip("running as root: chmod does not stop root's writes (see the 'output under a file' case)")
    parent = tmp / "read_only"
    parent.mkdir()
    parent.chmod(0o500)
    return _good(tmp, s, out=parent / "out")


def _ground_only(tmp: Path, s: Surveys) -> Inputs:
    return Inputs(s.ground_laz, s.ground_csv, tmp / "out")


def _single_pass(tmp: Path, s: Surveys) -> Inputs:
    return Inputs(s.single_pass / "survey.laz", s.single_pass / "trajectory.csv", tmp / "out")


CASES = [
    # input files
    Case("truncated LAZ", _truncated_laz, 2, ("survey_cut.laz", "truncated", "copy or export the file again")),
    Case(
        "LAS point format 0, no gps_time", _las_without_time(0), 2, ("no_time_pf0.las", "no gps_time", "point format 0")
    ),
    Case(
        "LAS point format 2, no gps_time", _las_without_time(2), 2, ("no_time_pf2.las", "no gps_time", "point format 2")
    ),
    Case("empty cloud", _empty_cloud, 2, ("empty.laz", "no points")),
    Case(
        "NaN gps_time", _nan_gps_time, 2, ("nan_times.laz", "NaN or infinite gps_time", "point 1,234"), validated=True
    ),
    Case("NaN header bounds", _nan_header_bounds, 2, ("nan_bounds.laz", "x bounds", "not finite"), validated=True),
    Case(
        "trajectory missing",
        lambda tmp, s: _good(tmp, s, trajectory=tmp / "nowhere.csv"),
        2,
        ("nowhere.csv", "does not exist"),
    ),
    Case(
        "shuffled trajectory",
        lambda tmp, s: _edited_csv(tmp, s, "shuffled.csv", _swap_rows),
        2,
        ("shuffled.csv", "line 102", "goes back from line 101", "sort it"),
    ),
    Case(
        "duplicated trajectory time",
        lambda tmp, s: _edited_csv(tmp, s, "duplicated.csv", _duplicate_row),
        2,
        ("duplicated.csv", "line 51", "repeats line 50", "remove the duplicate rows"),
    ),
    Case(
        "NaN in trajectory",
        lambda tmp, s: _edited_csv(tmp, s, "nan.csv", _nan_row),
        2,
        ("nan.csv", "line 40", "column 'z'", "not a finite number"),
    ),
    Case(
        "trajectory without yaw",
        lambda tmp, s: _edited_csv(tmp, s, "no_yaw.csv", _drop_column("yaw")),
        2,
        ("no_yaw.csv", "lacks the required column(s) yaw"),
    ),
    Case("TUM quaternion not unit", _tum_with_bad_quaternion, 2, ("traj.tum", "line 3", "norm 0.7071", "column order")),
    Case(
        "trajectory in GPS week seconds",
        lambda tmp, s: _edited_csv(tmp, s, "week.csv", _shift_times(_to_week_seconds)),
        2,
        (
            "survey.laz",
            "week.csv",
            "GPS week seconds",
            "adjusted standard GPS time",
            "do not overlap",
            "io.time_offset_s",
        ),
        validated=True,
    ),
    Case(
        "trajectory one hour off",
        lambda tmp, s: _edited_csv(tmp, s, "hour_off.csv", _shift_times(lambda t: t + 3600.0)),
        2,
        ("survey.laz", "hour_off.csv", "do not overlap", "time-zone shift of -1 h", "io.time_offset_s) = -3600 s"),
        validated=True,
    ),
    Case(
        "trajectory in degrees",
        _trajectory_in_degrees,
        2,
        ("survey.laz", "degrees.csv", "different coordinate systems"),
        validated=True,
    ),
    Case(
        "trajectory 500 m off the cloud",
        _trajectory_500_m_off,
        2,
        ("survey.laz", "shifted.csv", "lie a median 50", "io.max_point_range_m = 100 m", "offset"),
        validated=True,
    ),
    # an Applanix SBET and its smrmsg
    Case(
        "truncated SBET",
        _truncated_sbet,
        2,
        ("trajectory_sbet_cut.out", "136,100 bytes", "not a multiple of its 136-byte record", "truncated"),
    ),
    Case(
        "smrmsg of another run",
        _smrmsg_of_another_run,
        2,
        ("smrmsg_other_run.out", "trajectory_sbet.out", "do not overlap", "the same run, the same time base"),
    ),
    Case(
        "SBET latitude and longitude in degrees",
        _sbet_in_degrees,
        2,
        ("trajectory_sbet_degrees.out", "latitude_rad = 61.2", "look like degrees", "convert them to radians"),
    ),
    Case(
        "SBET mapped by --crs far from the cloud",
        _sbet_in_a_foreign_crs,
        2,
        ("survey.laz", "trajectory_sbet.out", "different coordinate systems", "(--crs EPSG:3006)", "check --crs"),
        validated=True,
    ),
    Case(
        "--smrmsg beside a CSV trajectory",
        _smrmsg_beside_a_csv,
        2,
        ("--smrmsg smrmsg.out goes with an Applanix SBET", "trajectory.csv is not one"),
    ),
    Case(
        "SBET beside a cloud naming no CRS",
        _sbet_beside_a_cloud_without_crs,
        2,
        ("trajectory_sbet.out is an SBET", "ground.laz names no coordinate system", "--crs"),
    ),
    Case(
        "SBET output without a CRS",
        _sbet_out_without_crs,
        2,
        ("--trajectory-format sbet", "ground_trajectory.csv", "ground.laz names no coordinate system", "--crs"),
    ),
    # configuration
    Case(
        "config unknown key",
        _config("[io]\nchunk_point = 20000\n"),
        2,
        ("cfg.toml", "unknown key io.chunk_point", "did you mean chunk_points"),
    ),
    Case(
        "config out of range",
        _config("[io]\nchunk_points = 5\n"),
        2,
        ("cfg.toml", "io.chunk_points = 5", "out of range", "allowed 10000 to 100000000"),
    ),
    Case(
        "config not a number",
        _config("[io]\ntime_offset_s = nan\n"),
        2,
        ("cfg.toml", "io.time_offset_s = nan", "not a finite number"),
    ),
    # outputs
    Case("output is the input", _output_is_input, 2, ("survey.laz", "exists and is not a folder")),
    Case("output folder holds the input", _output_folder_holds_input, 2, ("survey_folder", "holds the input")),
    Case("non-empty output folder", _non_empty_output, 2, ("out", "not empty", "--overwrite")),
    Case("output under a file", _output_under_a_file, 2, ("not_a_folder", "cannot create output folder")),
    Case("read-only output folder", _read_only_folder, 2, ("read_only", "cannot create output folder")),
    # surveys that offer nothing to correct
    Case("cloud with no stems", _ground_only, 3, ("ground.laz", "nothing to correct")),
    Case("survey never revisits a stem", _single_pass, 3, ("no stem was seen on two passes", "nothing")),
]


def assert_nothing_finished(folder: Path) -> None:
    """No output that looks complete, and no temporary file left behind."""
    if not folder.is_dir():
        return
    names = sorted(p.name for p in folder.iterdir())
    assert not [n for n in names if n in FINISHED_LOOKING], names
    assert not [n for n in names if n.endswith(".partial")], names


def run_cli(argv: list[str], capsys) -> tuple[int, str]:
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.err


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_exits_with_a_message_and_leaves_everything_as_it_was(case, surveys, tmp_path, capsys):
    inputs = case.build(tmp_path, surveys)
    before = {p: sha(p) for p in inputs.files() + [surveys.laz, surveys.csv]}
    code, err = run_cli(inputs.argv(), capsys)
    message = err.strip().splitlines()[-1] if err.strip() else ""
    hint = "\n(this case is caught by validate_inputs, phase 0 of correct())" if case.validated else ""
    assert code == case.code, err + hint
    assert message.startswith("error: "), err + hint
    for word in case.words:
        assert word in message, f"{word!r} not in {message!r}"
    assert "Traceback" not in err
    assert {p: sha(p) for p in before} == before, "an input file changed"
    assert_nothing_finished(inputs.out)
    if inputs.out != surveys.laz:
        assert_nothing_finished(surveys.revisit)


# --- the checks themselves, without the CLI ---------------------------------------------------------
def test_validate_inputs_reports_rate_span_and_nothing_outside(surveys):
    checked = validate_inputs(surveys.laz, surveys.csv)
    info = read_las_info(surveys.laz)
    assert checked.info.point_count == info.point_count
    assert checked.scan.exact and checked.scan.points_read == info.point_count
    assert checked.n_points_outside == 0 and checked.overlap.complete
    np.testing.assert_array_equal(checked.trajectory.origin_m, info.default_origin())
    assert any("200.0 Hz" in note for note in checked.notes)
    report = json.loads(json.dumps(checked.to_dict()))  # JSON-ready
    assert report["survey"]["points_outside_trajectory"] == 0
    assert report["trajectory"]["rate_hz"] == pytest.approx(200.0)


def test_points_outside_a_short_trajectory_are_counted(surveys, tmp_path):
    lines = surveys.csv_lines()
    short = tmp_path / "short.csv"
    short.write_text("\n".join(lines[: len(lines) // 2]) + "\n")  # the first half of the survey
    checked = validate_inputs(surveys.laz, short)
    t = read_points(surveys.laz).gps_time_s
    t1 = checked.trajectory.span_s[1]
    assert checked.n_points_outside == int(np.count_nonzero(t > t1)) > 0
    assert any(
        f"{checked.n_points_outside:,} points" in n and "outside the trajectory span" in n for n in checked.notes
    )


def test_large_clouds_are_sampled_in_windows(surveys):
    scan = survey_scan.scan_points(surveys.laz, full_scan_max_points=1_000)
    t = read_points(surveys.laz).gps_time_s
    assert not scan.exact and scan.points_read == survey_scan.SCAN_WINDOWS * survey_scan.SCAN_WINDOW_POINTS
    assert scan.time_span_s[1] == t.max()  # the last window ends at the last point
    assert scan.time_span_s[0] == t.min()


def test_a_trajectory_gap_is_reported(surveys, tmp_path):
    lines = surveys.csv_lines()
    gappy = tmp_path / "gappy.csv"
    gappy.write_text("\n".join(lines[:3001] + lines[3601:]) + "\n")  # 3 s without poses
    checked = validate_inputs(surveys.laz, gappy)
    gap = [n for n in checked.notes if "longer than 5 sampling intervals" in n]
    assert gap and "longest 3.005 s" in gap[0], checked.notes


def test_a_time_offset_from_the_config_lines_the_trajectory_up(surveys, tmp_path, capsys):
    from forestslam.config import load_config

    week = tmp_path / "week.csv"
    week.write_text("\n".join(_shift_times(_to_week_seconds)(surveys.csv_lines())) + "\n")
    with pytest.raises(TimeBaseError):
        validate_inputs(surveys.laz, week)
    t0 = float(surveys.csv_lines()[1].split(",")[0])
    cfg = tmp_path / "offset.toml"
    cfg.write_text(f"[io]\ntime_offset_s = {t0 - _to_week_seconds(t0)}\n")
    checked = validate_inputs(surveys.laz, week, load_config(cfg))
    assert checked.overlap.complete and any("shifted by" in n for n in checked.notes)


# --- safe outputs: a full disk, an interrupt ------------------------------------------------------------
class _DiskFillsUp(io.FileIO):
    """A file on a disk with ``room`` bytes left: writes past that fail with ENOSPC."""

    room = 0

    def write(self, data) -> int:
        n = len(memoryview(data))
        if n > _DiskFillsUp.room:
            raise OSError(errno.ENOSPC, "No space left on device")
        _DiskFillsUp.room -= n
        return super().write(data)


def _fill_disk_after(monkeypatch, room_bytes: int) -> None:
    _DiskFillsUp.room = room_bytes
    monkeypatch.setattr(las_write, "_open_output_file", lambda tmp: io.BufferedWriter(_DiskFillsUp(tmp, "w")))


@pytest.mark.parametrize("suffix", [".laz", ".las"])
def test_disk_full_while_rewriting_leaves_no_file(surveys, tmp_path, monkeypatch, suffix):
    src_hash = sha(surveys.laz)
    _fill_disk_after(monkeypatch, 100_000)
    dst = tmp_path / f"corrected{suffix}"
    with pytest.raises(OutputError, match=rf"corrected\{suffix}.*no space left on the device.*free some space"):
        rewrite_xyz(
            surveys.laz,
            dst,
            lambda block: block.xyz_m,
            origin_m=read_las_info(surveys.laz).default_origin(),
            chunk_points=20_000,
        )
    assert list(tmp_path.iterdir()) == []
    assert sha(surveys.laz) == src_hash


@pytest.mark.parametrize("suffix", [".laz", ".las"])
def test_disk_full_while_writing_points_leaves_no_file(tmp_path, monkeypatch, suffix):
    _fill_disk_after(monkeypatch, 50_000)
    xyz = ORIGIN_M + np.random.default_rng(0).uniform(0, 50, (100_000, 3))
    with pytest.raises(OutputError, match="no space left"):
        write_points(
            tmp_path / f"cloud{suffix}", xyz, gps_time_s=np.linspace(T0_S, T0_S + 10, len(xyz)), chunk_points=10_000
        )
    assert list(tmp_path.iterdir()) == []


def test_interrupt_while_writing_points_leaves_no_file(tmp_path, monkeypatch):
    calls = []

    def interrupt_on_second_chunk(writer, points, path):
        calls.append(len(points))
        if len(calls) == 2:
            raise KeyboardInterrupt
        writer.write_points(points)

    monkeypatch.setattr(las_write, "_write_record", interrupt_on_second_chunk)
    xyz = ORIGIN_M + np.random.default_rng(0).uniform(0, 50, (30_000, 3))
    with pytest.raises(KeyboardInterrupt):
        write_points(
            tmp_path / "cloud.laz", xyz, gps_time_s=np.linspace(T0_S, T0_S + 10, len(xyz)), chunk_points=10_000
        )
    assert len(calls) == 2 and list(tmp_path.iterdir()) == []


def test_correct_interrupted_mid_write_exits_130_and_leaves_no_file(surveys, tmp_path, monkeypatch, capsys):
    calls = []
    original = las_write._write_record

    def interrupt_after_first_chunk(writer, points, path):
        calls.append(path.name)
        if len(calls) == 2:  # the first chunk of corrected.laz is written, the second never
            raise KeyboardInterrupt
        original(writer, points, path)

    monkeypatch.setattr(las_write, "_write_record", interrupt_after_first_chunk)
    before = sha(surveys.laz), sha(surveys.csv)
    out = tmp_path / "out"
    code, err = run_cli(
        [
            "correct",
            str(surveys.laz),
            "--trajectory",
            str(surveys.csv),
            "--out",
            str(out),
            "--config",
            str(surveys.fast_config),
        ],
        capsys,
    )
    assert code == 130, err
    assert calls == ["corrected.laz", "corrected.laz"]
    assert "interrupted" in err and "Traceback" not in err
    assert not out.exists()  # neither corrected.laz nor its temporary file: the folder the run made is gone
    assert (sha(surveys.laz), sha(surveys.csv)) == before


def test_correct_terminated_mid_write_exits_143_and_leaves_no_file(surveys, tmp_path, monkeypatch, capsys):
    """SIGTERM (a scheduler's time limit, `kill`) unwinds like Ctrl-C instead of leaving .partial files."""
    calls = []
    original = las_write._write_record

    def terminate_after_first_chunk(writer, points, path):
        calls.append(path.name)
        if len(calls) == 2:  # the first chunk of corrected.laz is written, the second never
            os.kill(os.getpid(), signal.SIGTERM)
        original(writer, points, path)

    monkeypatch.setattr(las_write, "_write_record", terminate_after_first_chunk)
    before_handler = signal.getsignal(signal.SIGTERM)
    before = sha(surveys.laz), sha(surveys.csv)
    out = tmp_path / "out"
    code, err = run_cli(
        [
            "correct",
            str(surveys.laz),
            "--trajectory",
            str(surveys.csv),
            "--out",
            str(out),
            "--config",
            str(surveys.fast_config),
        ],
        capsys,
    )
    assert code == 143, err
    assert calls == ["corrected.laz", "corrected.laz"]
    assert err.strip().splitlines()[-1] == "terminated: no output was finished; partial files were removed"
    assert "Traceback" not in err
    assert not out.exists()
    assert (sha(surveys.laz), sha(surveys.csv)) == before
    assert signal.getsignal(signal.SIGTERM) == before_handler  # the CLI leaves the process as it found it


def test_correct_on_a_full_disk_exits_2_and_leaves_no_file(surveys, tmp_path, monkeypatch, capsys):
    _fill_disk_after(monkeypatch, 200_000)
    before = sha(surveys.laz), sha(surveys.csv)
    out = tmp_path / "out"
    code, err = run_cli(
        [
            "correct",
            str(surveys.laz),
            "--trajectory",
            str(surveys.csv),
            "--out",
            str(out),
            "--config",
            str(surveys.fast_config),
        ],
        capsys,
    )
    assert code == 2, err
    message = err.strip().splitlines()[-1]
    assert "corrected.laz" in message and "no space left on the device" in message and "free some space" in message
    assert "Traceback" not in err
    assert not out.exists()  # the folder the failed run created is gone with its temporary file
    assert (sha(surveys.laz), sha(surveys.csv)) == before


def test_interrupted_text_output_leaves_no_file(tmp_path):
    from forestslam.io.atomic import atomic_output

    with pytest.raises(KeyboardInterrupt):
        with atomic_output(tmp_path / "report.json") as tmp:
            tmp.write_text("{")
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_unreadable_and_truncated_inputs_are_named_before_any_work(surveys, tmp_path):
    cut = _truncated_laz(tmp_path, surveys).survey
    with pytest.raises(InputFormatError, match="survey_cut.laz is truncated"):
        read_las_info(cut)  # the header alone shows it: the LAZ chunk table lies past the end


def test_an_unwritable_or_full_output_folder_is_found_before_any_work(tmp_path):
    from forestslam.io.atomic import check_output_folder

    check_output_folder(tmp_path)
    assert list(tmp_path.iterdir()) == []  # the probe leaves nothing
    with pytest.raises(OutputError, match="MB free, but the outputs need about .* free some space"):
        check_output_folder(tmp_path, needed_bytes=10**18)
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(OutputError, match="a_file does not exist"):
        check_output_folder(blocker)
    if os.geteuid() != 0:  # root writes through chmod
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o500)
        try:
            with pytest.raises(OutputError, match="locked: permission denied; choose an output folder"):
                check_output_folder(locked)
        finally:
            locked.chmod(0o700)


def test_a_wrong_configured_offset_is_corrected_as_a_total(surveys):
    from forestslam.config import config_from_dict

    with pytest.raises(TimeBaseError) as error:
        validate_inputs(surveys.laz, surveys.csv, config_from_dict({"io": {"time_offset_s": 3600.0}}))
    message = str(error.value)
    assert "trajectory.csv (shifted by +3600.000 s, io.time_offset_s)" in message
    assert "io.time_offset_s) = +0 s (instead of the +3600.000 s set now)" in message
