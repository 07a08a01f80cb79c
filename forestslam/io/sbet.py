"""Applanix SBET trajectories and their smrmsg accuracy files: the file layouts, read and written, checked.

SBET ("smoothed best estimate of trajectory", POSPac's ``sbet_*.out``): no header, records of 17 little-endian
float64 (136 bytes) in the order of :data:`SBET_FIELDS`: time [s], latitude, longitude [rad], ellipsoidal height
[m], x, y, z velocity [m/s], roll, pitch, platform (true) heading, wander angle [rad], x, y, z body acceleration
[m/s²], x, y, z body angular rate [rad/s].

smrmsg (``smrmsg_*.out``): the same layout with 10 float64 (80 bytes) per record, :data:`SMRMSG_FIELDS`: time [s],
north, east, down position RMS [m], north, east, down velocity RMS [m/s], roll, pitch, heading RMS in
arc-minutes, as POSPac exports them. Arc-minutes are checked by size: the largest of the three columns'
medians must reach :data:`MIN_ATTITUDE_RMS_ARCMIN` (0.01′ = 0.6″, far better than any INS; the best
post-processed roll and pitch are about 0.15′). Radians would be some 3 400 times smaller (0.05° is 0.0009 rad)
and are refused. Degrees (60 times smaller than arc-minutes) cannot be told from a very good solution and are
not detected. An smrmsg usually has fewer records than its SBET (1 Hz against 200 Hz): it is interpolated
onto the SBET's times.

Velocities are in the wander frame: a north-east-down frame turned about down by the wander angle α, its x
axis at azimuth α (clockwise from true north): north = vx·cos α − vy·sin α, east = vx·sin α + vy·cos α,
down = vz. With α = 0 (what :func:`trajectory_to_sbet` writes without a template) x is north, y east, z down.
The sign of α is this module's reading of the wander-azimuth frame, not checked against a POSPac export;
positions and attitude do not depend on it, and the trajectory does not use velocities (they are written so
other software finds plausible values).

The conversion to and from a Trajectory in the project's map frame is in :mod:`forestslam.io.sbet_trajectory`
(on :mod:`forestslam.io.geodetic`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InputFormatError, OutputError
from .atomic import atomic_output

Array = NDArray[np.float64]

SBET_FIELDS = (
    "time_s",
    "latitude_rad",
    "longitude_rad",
    "height_m",
    "velocity_x_mps",
    "velocity_y_mps",
    "velocity_z_mps",
    "roll_rad",
    "pitch_rad",
    "heading_rad",
    "wander_angle_rad",
    "acceleration_x_mps2",
    "acceleration_y_mps2",
    "acceleration_z_mps2",
    "angular_rate_x_radps",
    "angular_rate_y_radps",
    "angular_rate_z_radps",
)
SMRMSG_FIELDS = (
    "time_s",
    "north_rms_m",
    "east_rms_m",
    "down_rms_m",
    "north_velocity_rms_mps",
    "east_velocity_rms_mps",
    "down_velocity_rms_mps",
    "roll_rms_arcmin",
    "pitch_rms_arcmin",
    "heading_rms_arcmin",
)
SBET_RECORD_BYTES = 8 * len(SBET_FIELDS)  # 136
SMRMSG_RECORD_BYTES = 8 * len(SMRMSG_FIELDS)  # 80
MIN_ATTITUDE_RMS_ARCMIN = 0.01
ARCMIN_PER_DEG = 60.0
TIME_MATCH_S = 1e-6  # a trajectory's times within this of a template's are the template's times

_DTYPE = np.dtype("<f8")
_ANGLE_FIELDS = ("roll_rad", "pitch_rad", "heading_rad", "wander_angle_rad")
ATTITUDE_RMS_FIELDS = ("roll_rms_arcmin", "pitch_rms_arcmin", "heading_rms_arcmin")


# --- records -------------------------------------------------------------------------------------------
def _freeze_columns(records: Any, names: tuple[str, ...]) -> None:
    """Copy each named field to a read-only (n,) float64 array, all of one length."""
    n = None
    for name in names:
        column = np.array(getattr(records, name), dtype=np.float64, order="C")
        if column.ndim != 1 or (n is not None and column.shape[0] != n):
            raise ValueError(f"{type(records).__name__}.{name} must be 1-D of length {n}, got shape {column.shape}")
        n = column.shape[0]
        column.setflags(write=False)
        object.__setattr__(records, name, column)


@dataclass(frozen=True, eq=False)
class SbetRecords:
    """The records of an SBET, one (n,) array per field, in the file's units (see the module docstring).

    ``source`` names the file the records came from, for messages ("" when built in memory).
    """

    time_s: Array
    latitude_rad: Array
    longitude_rad: Array
    height_m: Array  # ellipsoidal
    velocity_x_mps: Array  # wander frame
    velocity_y_mps: Array
    velocity_z_mps: Array
    roll_rad: Array
    pitch_rad: Array
    heading_rad: Array  # platform heading from true north
    wander_angle_rad: Array
    acceleration_x_mps2: Array  # body frame
    acceleration_y_mps2: Array
    acceleration_z_mps2: Array
    angular_rate_x_radps: Array  # body frame
    angular_rate_y_radps: Array
    angular_rate_z_radps: Array
    source: str = field(default="", compare=False, kw_only=True)

    def __post_init__(self) -> None:
        _freeze_columns(self, SBET_FIELDS)

    @classmethod
    def from_array(cls, values: ArrayLike, *, source: str = "") -> "SbetRecords":
        """From an (n, 17) array whose columns are :data:`SBET_FIELDS`."""
        values = np.asarray(values, dtype=np.float64)
        if values.ndim != 2 or values.shape[1] != len(SBET_FIELDS):
            raise ValueError(f"SBET records need an (n, {len(SBET_FIELDS)}) array, got shape {values.shape}")
        return cls(*values.T, source=source)

    def as_array(self) -> Array:
        """(n, 17) float64, columns :data:`SBET_FIELDS`: the file's layout."""
        return np.column_stack([getattr(self, name) for name in SBET_FIELDS])

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def span_s(self) -> tuple[float, float]:
        return float(self.time_s[0]), float(self.time_s[-1])


@dataclass(frozen=True, eq=False)
class SmrmsgRecords:
    """The records of an smrmsg accuracy file, one (n,) array per field: RMS in metres, metres per second and
    arc-minutes (see the module docstring). ``source`` names the file, for messages."""

    time_s: Array
    north_rms_m: Array
    east_rms_m: Array
    down_rms_m: Array
    north_velocity_rms_mps: Array
    east_velocity_rms_mps: Array
    down_velocity_rms_mps: Array
    roll_rms_arcmin: Array
    pitch_rms_arcmin: Array
    heading_rms_arcmin: Array
    source: str = field(default="", compare=False, kw_only=True)

    def __post_init__(self) -> None:
        _freeze_columns(self, SMRMSG_FIELDS)

    @classmethod
    def from_array(cls, values: ArrayLike, *, source: str = "") -> "SmrmsgRecords":
        """From an (n, 10) array whose columns are :data:`SMRMSG_FIELDS`."""
        values = np.asarray(values, dtype=np.float64)
        if values.ndim != 2 or values.shape[1] != len(SMRMSG_FIELDS):
            raise ValueError(f"smrmsg records need an (n, {len(SMRMSG_FIELDS)}) array, got shape {values.shape}")
        return cls(*values.T, source=source)

    def as_array(self) -> Array:
        """(n, 10) float64, columns :data:`SMRMSG_FIELDS`: the file's layout."""
        return np.column_stack([getattr(self, name) for name in SMRMSG_FIELDS])

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def span_s(self) -> tuple[float, float]:
        return float(self.time_s[0]), float(self.time_s[-1])


# --- checks shared by reading and writing ----------------------------------------------------------------
def record_label(i: int, n: int, record_bytes: int) -> str:
    return f"record {i + 1:,} of {n:,} (byte {i * record_bytes:,})"


def _common_problem(values: Array, names: tuple[str, ...]) -> str | None:
    """The first of: no records, a value not finite, times not increasing strictly; None when all is well."""
    n, record_bytes = values.shape[0], 8 * len(names)
    if n == 0:
        return "it has no records"
    bad_rows = np.flatnonzero(~np.all(np.isfinite(values), axis=1))
    if bad_rows.size:
        i = int(bad_rows[0])
        j = int(np.flatnonzero(~np.isfinite(values[i]))[0])
        return (
            f"{record_label(i, n, record_bytes)} has {names[j]} = {values[i, j]} (not a finite number); "
            f"{bad_rows.size:,} records have such values"
        )
    t = values[:, 0]
    steps = np.diff(t)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        i = int(bad[0])
        how = "repeats the time of" if steps[i] == 0 else "goes back in time from"
        return (
            f"times must increase strictly, but {record_label(i + 1, n, record_bytes)} at {t[i + 1]:.6f} s {how} "
            f"record {i + 1:,} at {t[i]:.6f} s ({bad.size:,} such steps)"
        )
    return None


def _sbet_problem(values: Array) -> str | None:
    problem = _common_problem(values, SBET_FIELDS)
    if problem:
        return problem
    n = values.shape[0]
    # Angles are radians; degrees show by range (latitude 61° is beyond π/2). Near the equator and Greenwich
    # degrees stay within the radian ranges and cannot be told apart.
    for name, limit, limit_name in (
        ("latitude_rad", math.pi / 2, "±π/2"),
        ("longitude_rad", 2 * math.pi, "±2π"),
        *((name, 2 * math.pi, "±2π") for name in _ANGLE_FIELDS),
    ):
        column = values[:, SBET_FIELDS.index(name)]
        beyond = np.flatnonzero(np.abs(column) > limit + 1e-9)
        if beyond.size:
            i = int(beyond[0])
            return (
                f"{record_label(i, n, SBET_RECORD_BYTES)} has {name} = {column[i]:.6g}, beyond {limit_name}: SBET "
                f"angles are radians and these look like degrees ({beyond.size:,} records); convert them to radians"
            )
    return None


def _smrmsg_problem(values: Array) -> str | None:
    problem = _common_problem(values, SMRMSG_FIELDS)
    if problem:
        return problem
    n = values.shape[0]
    negative = np.flatnonzero(np.any(values[:, 1:] < 0, axis=1))
    if negative.size:
        i = int(negative[0])
        j = 1 + int(np.flatnonzero(values[i, 1:] < 0)[0])
        where = record_label(i, n, SMRMSG_RECORD_BYTES)
        return f"{where} has {SMRMSG_FIELDS[j]} = {values[i, j]:g}, but an RMS cannot be negative"
    columns = [SMRMSG_FIELDS.index(name) for name in ATTITUDE_RMS_FIELDS]
    largest_median = float(np.max(np.median(values[:, columns], axis=0)))
    if largest_median < MIN_ATTITUDE_RMS_ARCMIN:
        return (
            f"its attitude RMS are tiny (the largest median of roll, pitch, heading RMS is {largest_median:.3g}, "
            f"below {MIN_ATTITUDE_RMS_ARCMIN:g} arc-minute, better than any INS): smrmsg attitude RMS are "
            f"arc-minutes and these look like radians (or are zero); convert them to arc-minutes"
        )
    return None


# --- reading and writing -----------------------------------------------------------------------------------
def _read_float64_records(path: Path, n_fields: int, what: str, other: tuple[str, int]) -> Array:
    """The file's values as (n, n_fields) float64, or InputFormatError naming the file and the problem."""
    record_bytes = 8 * n_fields
    try:
        if path.is_dir():
            raise InputFormatError(f"{what} file {path} is a folder, not a file")
        size = path.stat().st_size
    except FileNotFoundError:
        raise InputFormatError(f"{what} file {path} not found") from None
    except OSError as exc:
        raise InputFormatError(f"cannot read {what} file {path}: {exc.strerror or exc}") from None
    if size == 0:
        raise InputFormatError(
            f"{what} file {path} is empty (0 bytes); it should hold {record_bytes}-byte records "
            f"({n_fields} float64) and no header"
        )
    if size % record_bytes:
        other_what, other_bytes = other
        hint = (
            f"; its size is a multiple of {other_bytes} bytes: is it an {other_what} file?"
            if size % other_bytes == 0
            else ""
        )
        raise InputFormatError(
            f"{what} file {path} has {size:,} bytes, not a multiple of its {record_bytes}-byte record "
            f"({n_fields} little-endian float64): {size // record_bytes:,} whole records and {size % record_bytes} "
            f"bytes left over; the file is truncated or not an {what}{hint}"
        )
    try:
        values = np.fromfile(path, dtype=_DTYPE)
    except OSError as exc:
        raise InputFormatError(f"cannot read {what} file {path}: {exc.strerror or exc}") from None
    return values.astype(np.float64).reshape(-1, n_fields)


def read_sbet(path: str | Path) -> SbetRecords:
    """Read an SBET file and check it.

    Raises
    ------
    InputFormatError
        Missing or empty file, a size not a multiple of 136 bytes, values not finite, times not increasing
        strictly, latitude, longitude or attitude in degrees (by range: |latitude| > π/2, |longitude| or an
        attitude angle > 2π). The message names the file, the record and the problem.
    """
    path = Path(path)
    values = _read_float64_records(path, len(SBET_FIELDS), "SBET", ("smrmsg", SMRMSG_RECORD_BYTES))
    problem = _sbet_problem(values)
    if problem:
        raise InputFormatError(f"SBET file {path}: {problem}")
    return SbetRecords.from_array(values, source=str(path))


def read_smrmsg(path: str | Path) -> SmrmsgRecords:
    """Read an smrmsg accuracy file and check it.

    Raises
    ------
    InputFormatError
        Missing or empty file, a size not a multiple of 80 bytes, values not finite, times not increasing
        strictly, a negative RMS, attitude RMS in radians (by size, see the module docstring).
    """
    path = Path(path)
    values = _read_float64_records(path, len(SMRMSG_FIELDS), "smrmsg", ("SBET", SBET_RECORD_BYTES))
    problem = _smrmsg_problem(values)
    if problem:
        raise InputFormatError(f"smrmsg file {path}: {problem}")
    return SmrmsgRecords.from_array(values, source=str(path))


def _write_float64_records(path: Path, values: Array, protect: tuple[str | Path, ...]) -> Path:
    with atomic_output(path, protect=protect) as tmp:
        np.ascontiguousarray(values, dtype=_DTYPE).tofile(tmp)  # little-endian whatever the machine
    return path


def write_sbet(path: str | Path, records: SbetRecords, *, protect: tuple[str | Path, ...] = ()) -> Path:
    """Write ``records`` as an SBET file, atomically; refuses (OutputError) records :func:`read_sbet` would refuse."""
    path = Path(path)
    values = records.as_array()
    problem = _sbet_problem(values)
    if problem:
        raise OutputError(f"refusing to write SBET {path}: {problem}")
    return _write_float64_records(path, values, protect)


def write_smrmsg(path: str | Path, records: SmrmsgRecords, *, protect: tuple[str | Path, ...] = ()) -> Path:
    """Write ``records`` as an smrmsg file, atomically; refuses (OutputError) what :func:`read_smrmsg` would."""
    path = Path(path)
    values = records.as_array()
    problem = _smrmsg_problem(values)
    if problem:
        raise OutputError(f"refusing to write smrmsg {path}: {problem}")
    return _write_float64_records(path, values, protect)


# --- recognising an SBET -------------------------------------------------------------------------------------
TEXT_SUFFIXES = (".csv", ".txt", ".tum")


def looks_like_sbet(path: str | Path) -> bool:
    """An SBET by its name (``*.out``; ``*sbet*`` unless a text suffix, ``sbet_export.csv`` is text) or its
    content: binary, a whole number of 136-byte records, the first record's latitude and longitude in radians."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".out" or ("sbet" in path.name.lower() and suffix not in TEXT_SUFFIXES):
        return True
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(SBET_RECORD_BYTES)
    except OSError:
        return False
    if size == 0 or size % SBET_RECORD_BYTES or len(head) < SBET_RECORD_BYTES:
        return False
    if all(32 <= byte < 127 or byte in b"\t\r\n" for byte in head):  # a text trajectory
        return False
    first = np.frombuffer(head, "<f8")
    return bool(np.all(np.isfinite(first)) and abs(first[1]) <= np.pi / 2 and abs(first[2]) <= 2 * np.pi)
