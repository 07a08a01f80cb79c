"""The report's files: read a ``correct`` output folder, write the report into it (the only I/O here).

Every file is written complete or not at all (``forestslam.io.atomic``); ``report.json`` goes last.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np
from numpy.typing import NDArray

from ..errors import InputFormatError
from ..frontend.passes import ReportData
from ..frontend.quality import quality_names
from ..geometry.pose import Trajectory
from ..io.atomic import write_text
from ..io.geojson import write_point_geojson
from ..io.jsonio import write_json
from ..io.stems_table import StemTable, read_reference_stems, write_stem_table
from ..io.trajectory import read_text, read_trajectory

REPORT_DATA = "report_data.npz"
STEMS_BEFORE = "stems_input.csv"
MATCH_COLUMNS = ("ref_id", "dx", "dy", "error_m", "dbh_error_m")


@dataclass(frozen=True)
class RunFolder:
    """What a ``forestslam correct`` output folder holds, in the run's local frame.

    Attributes
    ----------
    path : the folder.
    report : report.json as written by ``correct`` (with any earlier ``accuracy`` section).
    origin_m : (3,) local origin of the run, world metres.
    stems_after : stems.csv (stems of the corrected cloud).
    stems_before : stems_input.csv (stems of the input cloud), None when the folder lacks it.
    input_trajectory, corrected_trajectory : the input trajectory and trajectory_corrected.csv.
    input_trajectory_path : where the input trajectory was read from.
    data : report_data.npz, None when the folder lacks it.
    missing : names of the optional files the folder lacks.
    """

    path: Path
    report: dict
    origin_m: NDArray[np.float64]
    stems_after: StemTable
    stems_before: StemTable | None
    input_trajectory: Trajectory
    corrected_trajectory: Trajectory
    input_trajectory_path: Path
    data: ReportData | None
    missing: tuple[str, ...]

    @property
    def inputs(self) -> dict:
        return self.report.get("inputs", {})


def _resolve_input(recorded: str, absolute: str | None, folder: Path) -> Path | None:
    """An input recorded in report.json: as given (from here), else its absolute path, else from the folder."""
    for candidate in (Path(recorded), *([Path(absolute)] if absolute else []), folder / recorded):
        if candidate.is_file():
            return candidate
    return None


def read_run_folder(out_dir: str | Path, trajectory: str | Path | None = None) -> RunFolder:
    """Read an output folder of ``forestslam correct``.

    Parameters
    ----------
    out_dir : the folder (report.json, stems.csv, trajectory_corrected.csv; stems_input.csv and
        report_data.npz when written by this version).
    trajectory : the input trajectory; None → the path report.json records under ``inputs``.

    Raises
    ------
    InputFormatError
        The folder or one of its files is missing or malformed (the message names it).
    """
    folder = Path(out_dir)
    if not folder.is_dir():
        raise InputFormatError(f"output folder {folder} does not exist or is not a folder")
    report_path = folder / "report.json"
    if not report_path.is_file():
        raise InputFormatError(f"{folder} holds no report.json: it is not an output folder of forestslam correct")
    try:
        report = json.loads(read_text(report_path, what="report"))
        origin = np.asarray(report["survey"]["origin_m"], dtype=np.float64).reshape(3)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise InputFormatError(f"{report_path} is not a report.json of forestslam correct ({exc})") from None
    for name in ("stems.csv", "trajectory_corrected.csv"):
        if not (folder / name).is_file():
            raise InputFormatError(f"{folder} lacks {name}: rerun forestslam correct into it")
    missing = []
    stems_after = read_reference_stems(folder / "stems.csv", origin_m=origin, allow_empty=True)
    stems_before = None
    if (folder / STEMS_BEFORE).is_file():
        stems_before = read_reference_stems(folder / STEMS_BEFORE, origin_m=origin, allow_empty=True)
    else:
        missing.append(STEMS_BEFORE)
    if trajectory is None:
        recorded = report.get("inputs", {}).get("trajectory")
        if recorded is None:
            raise InputFormatError(
                f"{report_path} does not record the input trajectory (written by an older "
                "forestslam): pass it with --trajectory"
            )
        absolute = report["inputs"].get("trajectory_absolute")
        found = _resolve_input(recorded, absolute, folder)
        if found is None:
            raise InputFormatError(
                f"the input trajectory {recorded} recorded in {report_path} is not found (from "
                f"here, as {absolute}, or from {folder}): pass it with --trajectory"
            )
        trajectory = found
    input_traj = read_trajectory(trajectory, origin_m=origin)
    corrected = read_trajectory(folder / "trajectory_corrected.csv", origin_m=origin)
    data = None
    if (folder / REPORT_DATA).is_file():
        try:
            with np.load(folder / REPORT_DATA) as arrays:
                data = ReportData.from_arrays(arrays)
        except (OSError, ValueError, KeyError) as exc:
            raise InputFormatError(f"{folder / REPORT_DATA} cannot be read ({exc}); rerun forestslam correct") from None
    else:
        missing.append(REPORT_DATA)
    return RunFolder(
        folder, report, origin, stems_after, stems_before, input_traj, corrected, Path(trajectory), data, tuple(missing)
    )


def stem_columns_with_match(table: StemTable, match_columns: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The table's columns (local x, y, z), earlier match columns dropped, the new ones appended."""
    columns: dict[str, np.ndarray] = {"id": table.id, "x": table.xy_m[:, 0], "y": table.xy_m[:, 1]}
    if table.z_m is not None:
        columns["z"] = table.z_m
    columns["dbh"] = table.dbh_m
    columns.update({k: v for k, v in table.extra.items() if k not in MATCH_COLUMNS})
    columns.update(match_columns)
    return columns


def _typed(values: np.ndarray) -> np.ndarray:
    """A text column as numbers when every value is one (integers stay integers), else as it is."""
    if values.dtype.kind not in "US":
        return values
    if values.dtype.kind == "U" and len(values) and all(v.lstrip("-").isdigit() for v in values):
        return values.astype(np.int64)
    try:
        return values.astype(np.float64)
    except ValueError:
        return values


def write_report_files(
    folder: Path,
    *,
    html: str,
    report: dict,
    stem_tables: Mapping[str, dict[str, np.ndarray]],
    geojson: dict | None,
    origin_m: NDArray[np.float64],
    protect: tuple[str | Path, ...] = (),
) -> dict[str, str]:
    """Write the stem tables, the GeoJSON, report.html and (last) report.json into ``folder``.

    Parameters
    ----------
    stem_tables : file name → columns (local x, y, z) for :func:`write_stem_table`.
    geojson : {"name", "columns", "epsg"} for a point layer of the stems, or None.
    protect : input files no output may replace.

    Returns
    -------
    file name → path of everything written.
    """
    written: dict[str, str] = {}
    for name, columns in stem_tables.items():
        written[name] = str(write_stem_table(folder / name, columns, origin_m=origin_m, protect=protect))
    if geojson is not None:
        c = geojson["columns"]
        props = {k: v if k in ("id", "ref_id") else _typed(v) for k, v in c.items() if k not in ("x", "y", "z")}
        if "quality" in c:
            props["quality_flags"] = quality_names(_typed(c["quality"]))
        z = c["z"] + origin_m[2] if "z" in c else None
        written[geojson["name"]] = str(
            write_point_geojson(
                folder / geojson["name"],
                c["x"] + origin_m[0],
                c["y"] + origin_m[1],
                props,
                z_m=z,
                epsg=geojson["epsg"],
                protect=protect,
            )
        )
    write_text(folder / "report.html", html, protect=protect)
    written["report.html"] = str(folder / "report.html")
    written["report.json"] = str(folder / "report.json")
    report = {**report, "accuracy": {**report["accuracy"], "outputs": sorted(written)}}  # names in the folder
    write_json(folder / "report.json", report)
    return written
