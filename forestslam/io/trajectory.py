"""Trajectory files: CSV ``time,x,y,z,roll,pitch,yaw`` (with optional 1-σ columns) and TUM.

CSV: a header (names case-insensitive, any order, extra columns ignored), comma or whitespace
separated; seconds, world metres (x east, y north, z up), degrees with R = Rz(yaw)·Ry(pitch)·Rx(roll);
optional 1-σ groups ``sx,sy,sz`` (m) and ``sroll,spitch,syaw`` (deg) as an SBET smrmsg companion
gives them. TUM: ``timestamp tx ty tz qx qy qz qw`` without header, quaternion body→world, ``#``
comments allowed. Lines starting with ``#`` are comments in both.

Reading is fast: numpy's C ``loadtxt`` straight from the file (~0.5 s and ~80 MB for 720 000 rows);
a line-by-line parse runs only to locate the line and column a message must name, or to get past
non-numeric extra columns. File line numbers are worked out only when a message needs one.
"""

from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InputFormatError, OutputError
from ..geometry.pose import Trajectory, rotation_from_rpy_deg, rpy_deg_from_rotation
from .atomic import atomic_output

REQUIRED_COLUMNS = ("time", "x", "y", "z", "roll", "pitch", "yaw")
SIGMA_XYZ_COLUMNS = ("sx", "sy", "sz")  # 1-σ position, m
SIGMA_RPY_COLUMNS = ("sroll", "spitch", "syaw")  # 1-σ attitude, deg
TUM_COLUMNS = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")
ORIGIN_STEP_M = 100.0  # the default local origin is the first pose floored to this step
FORMATS = ("csv", "tum")

_ANGLE_LIMITS_DEG = {"roll": 180.0, "pitch": 90.0, "yaw": 360.0}
_CHUNK_ROWS = 100_000  # rows formatted per write
_QUAT_NORM_TOLERANCE = 0.01  # TUM quaternions farther from unit norm are a wrong column order, not rounding


@dataclass(frozen=True)
class TrajectoryDecimals:
    """Decimals written per quantity; the defaults round-trip to 1 µs, 1 µm and 1e-8 deg."""

    time_s: int = 6
    xyz_m: int = 6
    rpy_deg: int = 8
    sigma: int = 6
    quat: int = 10


@dataclass(frozen=True)
class _Table:
    """Numeric columns of a text table, and where its rows sit in the file."""

    columns: dict[str, NDArray[np.float64]]  # name → (n,)
    line_numbers: Callable[[], NDArray[np.int64]]  # → (n,) 1-based file lines; computed only for messages

    @property
    def n_rows(self) -> int:
        return len(next(iter(self.columns.values())))

    def line(self, row: int) -> int:
        """1-based file line of data row ``row``."""
        return int(self.line_numbers()[row])


# --- reading -------------------------------------------------------------------------------------------
def read_trajectory(path: str | Path, *, origin_m: ArrayLike | None = None, time_offset_s: float = 0.0) -> Trajectory:
    """Read a CSV or TUM trajectory and check it row by row.

    Parameters
    ----------
    path : the file; TUM when its suffix is ``.tum`` or its first non-comment line is 8 numbers.
    origin_m : (3,) local origin in world metres subtracted from positions (float64 throughout);
        None → the first pose floored to 100 m in x, y and z.
    time_offset_s : seconds added to every time (e.g. to move a trajectory into the cloud's time base).

    Returns
    -------
    Trajectory
        Times (n,) s with the offset added, positions (n, 3) m relative to ``origin_m``, quaternions,
        and the 1-σ columns when the CSV has them.

    Raises
    ------
    InputFormatError
        Missing or unreadable file, empty file, missing columns, non-numeric or non-finite values,
        times not strictly increasing, angles out of range, zero quaternions, fewer than 2 rows; the
        message names the file, the line and the column.
    """
    path = Path(path)
    if not math.isfinite(time_offset_s):
        raise InputFormatError(f"time offset {time_offset_s} s for {path} is not a finite number")
    first = _first_content_line(path, what="trajectory")
    if first is None:
        raise InputFormatError(f"trajectory file {path} is empty (no data lines, only blanks or # comments)")
    line_index, line = first
    tokens = _split_header(line)
    if path.suffix.lower() == ".tum" or (len(tokens) == len(TUM_COLUMNS) and all(map(_is_number, tokens))):
        # TUM has no header: the first content line is already data.
        table = _parse_table(path, line_index, TUM_COLUMNS, TUM_COLUMNS, comma=False, layout="the TUM format")
        return _trajectory_from_tum(path, table, origin_m, time_offset_s)
    if all(map(_is_number, tokens)):
        raise InputFormatError(
            f"{path}, line {line_index + 1}: the file starts with {len(tokens)} numbers but has no header; "
            f"a CSV trajectory needs the header {','.join(REQUIRED_COLUMNS)} and a TUM one 8 columns "
            f"({' '.join(TUM_COLUMNS)})"
        )
    names = _header_names(path, line_index + 1, line)
    wanted = _wanted_csv_columns(path, names, line)
    table = _parse_table(path, line_index + 1, names, wanted, comma="," in line, layout="the header")
    return _trajectory_from_csv(path, table, origin_m, time_offset_s)


def read_text(path: Path, *, what: str) -> str:
    """The text of a UTF-8 file, BOM dropped, newlines as ``\\n``; failures are :class:`InputFormatError`."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise _open_error(path, what, exc) from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise InputFormatError(
            f"{what} file {path} is not a UTF-8 text file (undecodable byte at line {line})"
        ) from None
    return text.replace("\r\n", "\n").replace("\r", "\n") if "\r" in text else text


def _open_error(path: Path, what: str, exc: OSError) -> InputFormatError:
    if isinstance(exc, FileNotFoundError):
        return InputFormatError(f"{what} file {path} does not exist")
    if isinstance(exc, IsADirectoryError):
        return InputFormatError(f"{what} file {path} is a folder, not a file")
    if isinstance(exc, PermissionError):
        return InputFormatError(f"{what} file {path} cannot be read: permission denied")
    return InputFormatError(f"{what} file {path} cannot be read: {exc.strerror or exc}")


def _first_content_line(path: Path, *, what: str) -> tuple[int, str] | None:
    """(0-based line index, stripped line) of the first non-blank, non-# line, reading only that far."""
    try:
        with open(path, encoding="utf-8-sig") as f:
            for index, line in enumerate(f):
                stripped = line.strip()
                if stripped and not stripped.startswith("#"):
                    return index, stripped
    except OSError as exc:
        raise _open_error(path, what, exc) from None
    except UnicodeDecodeError:
        read_text(path, what=what)  # raises the message with the line number
        raise
    return None


def _split_header(line: str) -> list[str]:
    return [f.strip() for f in line.split(",")] if "," in line else line.split()


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _header_names(path: Path, line_no: int, line: str) -> list[str]:
    names = [n.strip().strip('"').strip("'").strip().lower() for n in _split_header(line)]
    if "," in line and len(names) > 1 and names[-1] == "":
        names.pop()  # a trailing comma
    for j, name in enumerate(names):
        if not name:
            raise InputFormatError(f"{path}, line {line_no}: header column {j + 1} has no name (header: {line!r})")
        if name in names[:j]:
            raise InputFormatError(f"{path}, line {line_no}: column {name!r} appears twice in the header {line!r}")
    return names


def _wanted_csv_columns(path: Path, names: list[str], line: str) -> tuple[str, ...]:
    missing = [c for c in REQUIRED_COLUMNS if c not in names]
    if missing:
        raise InputFormatError(
            f"{path}: the header lacks the required column(s) {', '.join(missing)} "
            f"(header found: {line!r}; expected {','.join(REQUIRED_COLUMNS)} in any order)"
        )
    wanted = list(REQUIRED_COLUMNS)
    for group in (SIGMA_XYZ_COLUMNS, SIGMA_RPY_COLUMNS):
        present = [c for c in group if c in names]
        if present and len(present) < len(group):
            absent = [c for c in group if c not in names]
            raise InputFormatError(
                f"{path}: the header has {', '.join(present)} but lacks {', '.join(absent)}; the 1-σ columns "
                f"{','.join(group)} come as a group of three or not at all (header found: {line!r})"
            )
        wanted += present
    return tuple(wanted)


def _parse_table(
    path: Path,
    skip_lines: int,
    names: tuple[str, ...] | list[str],
    wanted: tuple[str, ...],
    *,
    comma: bool,
    layout: str,
) -> _Table:
    """The ``wanted`` columns of the data lines after the first ``skip_lines`` lines of the file."""
    values = _parse_fast(path, skip_lines, len(names), comma)
    if values is None:
        return _parse_slow(path, skip_lines, names, wanted, comma=comma, layout=layout)
    columns = {c: np.ascontiguousarray(values[:, list(names).index(c)]) for c in wanted}
    return _Table(columns, functools.cache(lambda: _content_line_numbers(path, skip_lines)))


def _parse_fast(path: Path, skip_lines: int, n_columns: int, comma: bool) -> NDArray[np.float64] | None:
    """(rows, n_columns) values by numpy's C parser, or None when the slow path must look closer."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "input contained no data"
        try:
            values = np.loadtxt(
                path,
                dtype=np.float64,
                delimiter="," if comma else None,
                comments="#",
                skiprows=skip_lines,
                ndmin=2,
                encoding="utf-8-sig",
            )
        except (ValueError, OSError):  # a non-number, an empty field, a row of another length, bad bytes
            return None
    if values.size == 0:
        return np.empty((0, n_columns))
    return values if values.shape[1] == n_columns else None


def _content_line_numbers(path: Path, skip_lines: int) -> NDArray[np.int64]:
    """1-based file line of each data row, skipping blank and comment lines as the parsers do."""
    lines = read_text(path, what="trajectory").split("\n")
    return np.array([k + 1 for k in range(skip_lines, len(lines)) if _content(lines[k])], dtype=np.int64)


def _content(line: str) -> str:
    """The line without its ``#`` comment and surrounding blanks."""
    return line.split("#", 1)[0].strip()


def _parse_slow(
    path: Path,
    skip_lines: int,
    names: tuple[str, ...] | list[str],
    wanted: tuple[str, ...],
    *,
    comma: bool,
    layout: str,
) -> _Table:
    """Line-by-line parse that names the first line and column that cannot be read."""
    rows: list[list[str]] = []
    line_no: list[int] = []
    n_names = len(names)
    lines = read_text(path, what="trajectory").split("\n")
    for k in range(skip_lines, len(lines)):
        s = _content(lines[k])
        if not s:
            continue
        fields = [f.strip() for f in s.split(",")] if comma else s.split()
        if comma and len(fields) == n_names + 1 and fields[-1] == "":
            fields.pop()  # a trailing comma
        if len(fields) != n_names:
            raise InputFormatError(
                f"{path}, line {k + 1}: {len(fields)} values where {layout} has {n_names} columns ({','.join(names)})"
            )
        rows.append(fields)
        line_no.append(k + 1)
    line_numbers = np.asarray(line_no, dtype=np.int64)
    columns = {}
    for name in wanted:
        j = list(names).index(name)
        column = [r[j] for r in rows]
        try:
            columns[name] = np.array(column, dtype=np.float64)
        except ValueError:
            columns[name] = float_column(path, column, line_numbers, name)
    return _Table(columns, lambda: line_numbers)


def float_column(path: Path, column: list[str], lines: NDArray[np.int64], name: str) -> NDArray[np.float64]:
    """Parse one text column as floats; InputFormatError naming the file, line and column on a bad value."""
    out = np.empty(len(column))
    for i, v in enumerate(column):
        try:
            out[i] = float(v)
        except ValueError:
            what = "is empty" if v == "" else f"has {v!r}, which is not a number"
            raise InputFormatError(f"{path}, line {lines[i]}, column '{name}' {what}") from None
    return out


def _check_rows(path: Path, table: _Table, time_name: str) -> None:
    """Row count, finiteness and strictly increasing times, naming the first offending line."""
    n = table.n_rows
    if n < 2:
        raise InputFormatError(f"{path}: a trajectory needs at least 2 data rows, found {n}")
    for name, values in table.columns.items():
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            i = bad[0]
            raise InputFormatError(
                f"{path}, line {table.line(i)}, column '{name}' has {values[i]}, which is not a finite number"
            )
    t = table.columns[time_name]
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        i = bad[0]
        n_repeats, n_back = int(np.count_nonzero(dt == 0)), int(np.count_nonzero(dt < 0))
        tally = " and ".join(
            _plural(n, what) for n, what in ((n_repeats, "repeated time"), (n_back, "step back in time")) if n
        )
        if t[i + 1] == t[i]:
            problem, fix = f"repeats line {table.line(i)} ({t[i]:.6f} s)", "remove the duplicate rows"
        else:
            problem, fix = f"goes back from line {table.line(i)} ({t[i]:.6f} s)", "sort it by time"
        if n_repeats and n_back:
            fix = "sort it by time and remove the duplicate rows"
        raise InputFormatError(
            f"{path}, column '{time_name}': times must increase strictly, but line {table.line(i + 1)} "
            f"({t[i + 1]:.6f} s) {problem}; the file has {tally}: {fix}"
        )


def _plural(n: int, what: str) -> str:
    return f"{n:,} {what}{'' if n == 1 else 's'}"


def _check_range(path: Path, table: _Table, name: str, low: float, high: float, unit: str) -> None:
    values = table.columns[name]
    bad = np.flatnonzero((values < low) | (values > high))
    if bad.size:
        i = bad[0]
        allowed = f"outside [{low:g}, {high:g}] {unit}" if math.isfinite(high) else "but cannot be negative"
        raise InputFormatError(f"{path}, line {table.line(i)}, column '{name}' has {values[i]:g} {unit}, {allowed}")


def local_origin(world_first_m: NDArray[np.float64], origin_m: ArrayLike | None) -> NDArray[np.float64]:
    """``origin_m`` checked as (3,) finite metres, or None → ``world_first_m`` (3,) floored to 100 m."""
    if origin_m is None:
        return np.floor(world_first_m / ORIGIN_STEP_M) * ORIGIN_STEP_M
    origin = np.asarray(origin_m, dtype=np.float64)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise ValueError(f"origin_m must be 3 finite numbers (x, y, z metres), got {origin_m!r}")
    return origin


def _trajectory_from_csv(path: Path, table: _Table, origin_m: ArrayLike | None, time_offset_s: float) -> Trajectory:
    _check_rows(path, table, "time")
    for name, limit in _ANGLE_LIMITS_DEG.items():
        _check_range(path, table, name, -limit, limit, "deg")
    for name in SIGMA_XYZ_COLUMNS + SIGMA_RPY_COLUMNS:
        if name in table.columns:
            unit = "m" if name in SIGMA_XYZ_COLUMNS else "deg"
            _check_range(path, table, name, 0.0, math.inf, unit)  # a 1-σ
    c = table.columns
    world = np.column_stack([c["x"], c["y"], c["z"]])
    origin = local_origin(world[0], origin_m)
    sigmas = {}
    if "sx" in c:
        sigmas["sigma_xyz_m"] = np.column_stack([c[n] for n in SIGMA_XYZ_COLUMNS])
    if "sroll" in c:
        sigmas["sigma_rpy_deg"] = np.column_stack([c[n] for n in SIGMA_RPY_COLUMNS])
    rpy = np.column_stack([c["roll"], c["pitch"], c["yaw"]])
    return Trajectory(
        c["time"] + time_offset_s, world - origin, rotation_from_rpy_deg(rpy).as_quat(), origin_m=origin, **sigmas
    )


def _trajectory_from_tum(path: Path, table: _Table, origin_m: ArrayLike | None, time_offset_s: float) -> Trajectory:
    _check_rows(path, table, "timestamp")
    c = table.columns
    quat = np.column_stack([c["qx"], c["qy"], c["qz"], c["qw"]])
    norm = np.linalg.norm(quat, axis=1)
    zero = np.flatnonzero(norm < 1e-12)
    if zero.size:
        raise InputFormatError(
            f"{path}, line {table.line(zero[0])}, columns 'qx,qy,qz,qw': the quaternion has zero norm "
            f"and is no rotation"
        )
    off = np.flatnonzero(np.abs(norm - 1.0) > _QUAT_NORM_TOLERANCE)
    if off.size:
        i = off[0]
        raise InputFormatError(
            f"{path}, line {table.line(i)}, columns 'qx,qy,qz,qw': the quaternion has norm {norm[i]:.4g}, not 1 "
            f"(±{_QUAT_NORM_TOLERANCE:g}), so it is no unit rotation; check the column order (TUM is "
            f"{' '.join(TUM_COLUMNS)}, scalar last) and that the columns are a quaternion"
        )
    world = np.column_stack([c["tx"], c["ty"], c["tz"]])
    origin = local_origin(world[0], origin_m)
    return Trajectory(c["timestamp"] + time_offset_s, world - origin, quat, origin_m=origin)


# --- writing -------------------------------------------------------------------------------------------
def write_trajectory(
    path: str | Path,
    trajectory: Trajectory,
    *,
    fmt: str = "csv",
    include_sigmas: bool = True,
    decimals: TrajectoryDecimals = TrajectoryDecimals(),
    protect: tuple[str | Path, ...] = (),
) -> Path:
    """Write a trajectory in world coordinates (origin added back), atomically.

    Parameters
    ----------
    path : output file.
    trajectory : the poses to write.
    fmt : ``"csv"`` (header ``time,x,y,z,roll,pitch,yaw`` and, with ``include_sigmas`` and sigmas
        present, ``sx,sy,sz`` and/or ``sroll,spitch,syaw``) or ``"tum"`` (a ``#`` comment, then
        ``timestamp tx ty tz qx qy qz qw``; TUM has no place for sigmas).
    decimals : digits after the point per quantity; the defaults make write → read exact to
        1e-6 s, 1e-6 m and 1e-7 deg.
    protect : input files the output must never replace.

    Returns
    -------
    Path of the written file.
    """
    if fmt not in FORMATS:
        raise OutputError(f"cannot write trajectory format {fmt!r}: choose one of {', '.join(FORMATS)}")
    world = trajectory.xyz_m + trajectory.origin_m
    d = decimals
    if fmt == "tum":
        header = "# " + " ".join(TUM_COLUMNS)
        blocks = [(trajectory.time_s[:, None], d.time_s), (world, d.xyz_m), (trajectory.quat_xyzw, d.quat)]
        sep = " "
    else:
        header = ",".join(REQUIRED_COLUMNS)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # gimbal lock: the rotation is still exact
            rpy = rpy_deg_from_rotation(trajectory.rotations)
        blocks = [(trajectory.time_s[:, None], d.time_s), (world, d.xyz_m), (rpy, d.rpy_deg)]
        for names, sigma in (
            (SIGMA_XYZ_COLUMNS, trajectory.sigma_xyz_m),
            (SIGMA_RPY_COLUMNS, trajectory.sigma_rpy_deg),
        ):
            if include_sigmas and sigma is not None:
                header += "," + ",".join(names)
                blocks.append((sigma, d.sigma))
        sep = ","
    values = np.hstack([b for b, _ in blocks])
    row_format = sep.join(f"%.{n}f" for b, n in blocks for _ in range(b.shape[1])) + "\n"
    path = Path(path)
    with atomic_output(path, protect=protect) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="\n") as f:
            f.write(header + "\n")
            for start in range(0, len(values), _CHUNK_ROWS):
                rows = values[start : start + _CHUNK_ROWS].tolist()
                f.write("".join([row_format % tuple(r) for r in rows]))
    return path


# --- summary -------------------------------------------------------------------------------------------
def trajectory_summary(traj: Trajectory, *, gap_factor: float = 5.0) -> dict[str, Any]:
    """Numbers that describe a trajectory, JSON-ready.

    Returns
    -------
    dict
        ``n_samples``; ``span_s`` [start, end] and ``duration_s``; ``rate_hz`` (median);
        ``gaps``: a list of ``{"start_s", "length_s"}`` for sample intervals longer than
        ``gap_factor`` median intervals; ``path_length_m`` (3-D, summed over samples);
        ``origin_m`` [x, y, z].
    """
    dt = np.diff(traj.time_s)
    median_dt = float(np.median(dt))
    gap = np.flatnonzero(dt > gap_factor * median_dt)
    t0, t1 = traj.span_s
    return {
        "n_samples": len(traj),
        "span_s": [t0, t1],
        "duration_s": t1 - t0,
        "rate_hz": 1.0 / median_dt,
        "gaps": [{"start_s": float(traj.time_s[i]), "length_s": float(dt[i])} for i in gap],
        "path_length_m": float(np.sum(np.linalg.norm(np.diff(traj.xyz_m, axis=0), axis=1))),
        "origin_m": [float(v) for v in traj.origin_m],
    }
