"""Stem tables: the reference tree list a survey is checked against, and the stems forestslam finds.

A table is a CSV with a header ``id,x,y,dbh`` (optional ``z``; names case-insensitive, any order,
more columns kept as text): stem centre in world metres (x east, y north, z up) and diameter at
breast height (1.3 m above ground) in metres. Comma, tab or semicolon separated; ``"``-quoted fields
allowed.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InputFormatError, OutputError
from .atomic import atomic_output
from .trajectory import float_column, local_origin, read_text

REQUIRED_COLUMNS = ("id", "x", "y", "dbh")
OPTIONAL_COLUMNS = ("z",)
DBH_MAX_M = 3.0  # the thickest trees on Earth; anything above is a unit mistake
COORDINATE_DECIMALS = 3  # mm
DBH_DECIMALS = 4  # 0.1 mm
FLOAT_DECIMALS = 6  # other float columns


@dataclass(frozen=True)
class StemTable:
    """Stems with their position and diameter.

    Attributes
    ----------
    id : (n,) str, unique.
    xy_m : (n, 2) stem centre relative to ``origin_m``, metres.
    z_m : (n,) height of the stem position relative to ``origin_m[2]``, metres; None without a z column.
    dbh_m : (n,) diameter at 1.3 m above ground, metres.
    origin_m : (3,) local origin in world metres.
    extra : the other columns by (lower-case) name, each (n,) str, as written in the file.
    line : (n,) int64 1-based line of each row in the file it was read from (None when not read
        from a file), so later checks can name the row.
    """

    id: NDArray[np.str_]
    xy_m: NDArray[np.float64]
    z_m: NDArray[np.float64] | None
    dbh_m: NDArray[np.float64]
    origin_m: NDArray[np.float64]
    extra: dict[str, NDArray[np.str_]] = field(default_factory=dict)
    line: NDArray[np.int64] | None = None

    def __len__(self) -> int:
        return int(self.id.shape[0])

    @property
    def world_xy_m(self) -> NDArray[np.float64]:
        """(n, 2) stem centres in world metres."""
        return self.xy_m + self.origin_m[:2]


# --- reading -------------------------------------------------------------------------------------------
def read_reference_stems(
    path: str | Path, *, origin_m: ArrayLike | None = None, allow_empty: bool = False
) -> StemTable:
    """Read a stem table and check every row.

    Parameters
    ----------
    path : CSV file with columns ``id,x,y,dbh`` and optionally ``z`` (world metres, dbh in metres).
    origin_m : (3,) local origin in world metres subtracted from x, y, z (use the trajectory's);
        None → the first stem floored to 100 m (z: floored too, or 0 without a z column).
    allow_empty : a header without rows gives an empty table instead of an error (a survey in
        which no stem was found writes such a table).

    Returns
    -------
    StemTable

    Raises
    ------
    InputFormatError
        Missing or unreadable file, empty table, missing columns, rows of the wrong length,
        non-numeric or non-finite values, empty or duplicate ids (both rows named), dbh ≤ 0 or
        > 3 m (with a hint when the values look like centimetres or millimetres).
    """
    path = Path(path)
    rows, line_no = _read_rows(path)
    if not rows:
        raise InputFormatError(f"stem table {path} is empty: expected a header {','.join(REQUIRED_COLUMNS)}")
    header, header_line, rows, line_no = rows[0], line_no[0], rows[1:], line_no[1:]
    names = _header_names(path, header_line, header)
    missing = [c for c in REQUIRED_COLUMNS if c not in names]
    if missing:
        raise InputFormatError(
            f"{path}: the header lacks the required column(s) {', '.join(missing)} "
            f"(header found: {','.join(header)!r}; expected {','.join(REQUIRED_COLUMNS)}[,z] in any order)"
        )
    if not rows:
        if allow_empty:  # origin None → zeros: there is no first stem to floor
            return _empty_table(names, local_origin(np.zeros(3), origin_m))
        raise InputFormatError(f"stem table {path} has a header but no stems")
    for fields, line in zip(rows, line_no):
        if len(fields) != len(names):
            raise InputFormatError(
                f"{path}, line {line}: {len(fields)} values where the header has {len(names)} columns "
                f"({','.join(names)})"
            )
    text_columns = {name: [r[j].strip() for r in rows] for j, name in enumerate(names)}
    return _checked_table(path, text_columns, np.asarray(line_no, dtype=np.int64), origin_m)


def _checked_table(
    path: Path, text_columns: dict[str, list[str]], lines: NDArray[np.int64], origin_m: ArrayLike | None
) -> StemTable:
    """The table of the rows' text columns: ids and numbers checked, coordinates around the local origin."""
    ids = _check_ids(path, text_columns["id"], lines)
    numbers = {
        name: _numeric_column(path, text_columns[name], lines, name)
        for name in ("x", "y", "dbh", *(c for c in OPTIONAL_COLUMNS if c in text_columns))
    }
    _check_dbh(path, numbers["dbh"], lines)

    first = np.array([numbers["x"][0], numbers["y"][0], numbers["z"][0] if "z" in numbers else 0.0])
    origin = local_origin(first, origin_m)
    extra = {
        name: np.array(values, dtype=str)
        for name, values in text_columns.items()
        if name not in REQUIRED_COLUMNS + OPTIONAL_COLUMNS
    }
    return StemTable(
        id=ids,
        xy_m=np.column_stack([numbers["x"], numbers["y"]]) - origin[:2],
        z_m=numbers["z"] - origin[2] if "z" in numbers else None,
        dbh_m=numbers["dbh"],
        origin_m=origin,
        extra=extra,
        line=lines,
    )


def _empty_table(names: list[str], origin: NDArray[np.float64]) -> StemTable:
    extra = {name: np.empty(0, dtype=str) for name in names if name not in REQUIRED_COLUMNS + OPTIONAL_COLUMNS}
    return StemTable(
        np.empty(0, dtype=str),
        np.empty((0, 2)),
        np.empty(0) if "z" in names else None,
        np.empty(0),
        origin,
        extra,
        np.empty(0, np.int64),
    )


def check_stems_in_extent(
    table: StemTable,
    path: str | Path,
    extent_min_xy_m: ArrayLike,
    extent_max_xy_m: ArrayLike,
    *,
    margin_m: float,
    what: str = "the survey",
) -> None:
    """Raise when a stem lies farther than ``margin_m`` outside a rectangle, naming its row.

    A stem far outside the scanned area is a wrong coordinate (a typo, swapped x and y, another CRS),
    not a tree the survey missed: left in, it would count as missed and lower completeness.

    Parameters
    ----------
    table : stems as read by :func:`read_reference_stems` (its ``line`` names the rows).
    path : the file, for the message.
    extent_min_xy_m, extent_max_xy_m : (2,) corners of the rectangle, world metres (easting, northing).
    margin_m : how far outside the rectangle a stem may lie, metres.
    what : what the rectangle is, for the message.

    Raises
    ------
    InputFormatError
        Naming the first offending line, its id, coordinates and distance, and how many rows are out.
    """
    lo = np.asarray(extent_min_xy_m, dtype=np.float64).reshape(2)
    hi = np.asarray(extent_max_xy_m, dtype=np.float64).reshape(2)
    xy = table.world_xy_m
    outside_by = np.hypot(*np.maximum(np.maximum(lo - xy, xy - hi), 0.0).T) if len(xy) else np.empty(0)
    bad = np.flatnonzero(outside_by > margin_m)
    if not bad.size:
        return
    i = bad[0]
    line = f"line {int(table.line[i])}" if table.line is not None else f"row {i + 1}"
    others = f"; {len(bad) - 1} more row(s) lie that far out" if len(bad) > 1 else ""
    raise InputFormatError(
        f"{path}, {line}: stem {str(table.id[i])!r} at ({xy[i, 0]:.2f}, {xy[i, 1]:.2f}) lies {outside_by[i]:.1f} m "
        f"outside {what} ({lo[0]:.1f}–{hi[0]:.1f} E, {lo[1]:.1f}–{hi[1]:.1f} N; {margin_m:g} m allowed){others}. "
        "Check its coordinates (same CRS as the cloud, x easting, y northing) or remove the row"
    )


def stem_sigmas(table: StemTable, path: str | Path, default_m: float) -> NDArray[np.float64]:
    """(n,) horizontal 1-σ of each stem's position: its ``sigma_xy`` column (metres) where the row gives
    one, else ``default_m``.

    Raises
    ------
    InputFormatError
        A ``sigma_xy`` that is not a positive finite number, naming the line.
    """
    out = np.full(len(table), float(default_m))
    for i, text in enumerate(str(v) for v in table.extra.get("sigma_xy", ())):
        if not text.strip():
            continue
        try:
            value = float(text)
        except ValueError:
            value = float("nan")
        if not (np.isfinite(value) and value > 0):
            line = f"line {int(table.line[i])}" if table.line is not None else f"row {i + 1}"
            raise InputFormatError(
                f"{path}, {line}: sigma_xy {text!r} must be a positive number of metres "
                "(the 1-sigma of the stem's surveyed position), or left empty for the default"
            )
        out[i] = value
    return out


def _read_rows(path: Path) -> tuple[list[list[str]], list[int]]:
    """Fields of every non-blank, non-``#`` line and its 1-based line number."""
    text = read_text(path, what="stem table")
    lines = text.split("\n")
    first = next((ln for ln in lines if ln.strip() and not ln.lstrip().startswith("#")), "")
    delimiter = next((d for d in (",", "\t", ";") if d in first), None)
    rows, line_no = [], []
    for k, line in enumerate(lines):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        if delimiter is None:
            fields = line.split()
        else:
            try:
                fields = next(csv.reader([line], delimiter=delimiter, skipinitialspace=True))
            except csv.Error as exc:
                raise InputFormatError(f"{path}, line {k + 1}: cannot split the line into fields ({exc})") from None
        rows.append(fields)
        line_no.append(k + 1)
    return rows, line_no


def _header_names(path: Path, line: int, header: list[str]) -> list[str]:
    names = [h.strip().lower() for h in header]
    for j, name in enumerate(names):
        if not name:
            raise InputFormatError(f"{path}, line {line}: header column {j + 1} has no name")
        if name in names[:j]:
            raise InputFormatError(f"{path}, line {line}: column {name!r} appears twice in the header")
    return names


def _check_ids(path: Path, ids: list[str], lines: NDArray[np.int64]) -> NDArray[np.str_]:
    first_row: dict[str, int] = {}
    for i, stem_id in enumerate(ids):
        if not stem_id:
            raise InputFormatError(f"{path}, line {lines[i]}, column 'id' is empty: every stem needs an id")
        if stem_id in first_row:
            raise InputFormatError(
                f"{path}, column 'id': {stem_id!r} on line {lines[i]} repeats the id of line "
                f"{lines[first_row[stem_id]]}; ids must be unique"
            )
        first_row[stem_id] = i
    return np.array(ids, dtype=str)


def _numeric_column(path: Path, values: list[str], lines: NDArray[np.int64], name: str) -> NDArray[np.float64]:
    out = float_column(path, values, lines, name)
    bad = np.flatnonzero(~np.isfinite(out))
    if len(bad):
        i = bad[0]
        raise InputFormatError(f"{path}, line {lines[i]}, column '{name}' has {values[i]!r}, which is not finite")
    return out


def _check_dbh(path: Path, dbh_m: NDArray[np.float64], lines: NDArray[np.int64]) -> None:
    bad = np.flatnonzero((dbh_m <= 0.0) | (dbh_m > DBH_MAX_M))
    if not bad.size:
        return
    i = bad[0]
    unit_hint = ""
    median = float(np.median(dbh_m[dbh_m > 0])) if np.any(dbh_m > 0) else 0.0
    if dbh_m[i] > DBH_MAX_M and 3.0 <= median <= 300.0:
        unit_hint = (
            f"; the values (median {median:g}) look like centimetres: the column 'dbh' must be in "
            f"metres, so divide by 100"
        )
    elif dbh_m[i] > DBH_MAX_M and 300.0 < median <= 3000.0:
        unit_hint = (
            f"; the values (median {median:g}) look like millimetres: the column 'dbh' must be in "
            f"metres, so divide by 1000"
        )
    raise InputFormatError(
        f"{path}, line {lines[i]}, column 'dbh' has {dbh_m[i]:g} m, outside (0, {DBH_MAX_M:g}] m{unit_hint}"
    )


# --- writing -------------------------------------------------------------------------------------------
def write_stem_table(
    path: str | Path,
    columns: Mapping[str, ArrayLike],
    *,
    origin_m: ArrayLike,
    first: tuple[str, ...] = ("id", "x", "y", "z", "dbh"),
    protect: tuple[str | Path, ...] = (),
) -> Path:
    """Write stems as CSV, atomically: the ``first`` columns present, in that order, then the others.

    Parameters
    ----------
    path : output file.
    columns : name → (n,) values; ``x``, ``y``, ``z`` are local metres (``origin_m`` is added back)
        and are written with mm precision, ``dbh`` with 0.1 mm; other floats with up to 6 decimals
        (trailing zeros dropped), integers, booleans and strings as they are (quoted when needed).
        ``id`` is required.
    origin_m : (3,) local origin in world metres.
    first : columns that lead the header when present.
    protect : input files the output must never replace.

    Returns
    -------
    Path of the written file; :func:`read_reference_stems` reads it back.
    """
    origin = np.asarray(origin_m, dtype=np.float64).reshape(3)
    arrays = {name.lower(): np.asarray(values) for name, values in columns.items()}
    if "id" not in arrays:
        raise OutputError(f"cannot write stem table {path}: the columns lack 'id' (have {', '.join(arrays)})")
    lengths = {name: a.shape for name, a in arrays.items() if a.ndim != 1 or len(a) != len(arrays["id"])}
    if lengths:
        raise OutputError(
            f"cannot write stem table {path}: columns {lengths} are not 1-D of the id column's "
            f"length {len(arrays['id'])}"
        )
    order = [c for c in first if c in arrays] + [c for c in arrays if c not in first]
    offset = {"x": origin[0], "y": origin[1], "z": origin[2]}
    text = [
        _format_column(arrays[c] + offset[c], COORDINATE_DECIMALS, trim=False)
        if c in offset
        else _format_column(arrays[c], DBH_DECIMALS, trim=False)
        if c == "dbh"
        else _format_column(arrays[c], FLOAT_DECIMALS, trim=True)
        for c in order
    ]
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(order)
    writer.writerows(zip(*text))
    path = Path(path)
    with atomic_output(path, protect=protect) as tmp:
        tmp.write_text(buffer.getvalue(), encoding="utf-8")
    return path


def _format_column(values: NDArray, decimals: int, *, trim: bool) -> list[str]:
    """Text of one column: floats with ``decimals`` (``trim``: trailing zeros dropped), the rest via str."""
    if values.dtype.kind != "f":
        return [str(v) for v in values.tolist()]
    text = [f"{v:.{decimals}f}" for v in values.tolist()]
    if trim:
        text = [s.rstrip("0").rstrip(".") if "." in s else s for s in text]
        text = ["0" if s == "-0" else s for s in text]
    return text
