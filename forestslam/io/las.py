"""LAS/LAZ point clouds: header facts, points around a local origin, streamed rewrites.

Survey coordinates are large (x ≈ 385 000 m, y ≈ 6 790 000 m), so every coordinate leaves this module
relative to a local origin, ``xyz_local = xyz_world − origin_m``, computed in float64 straight from the
stored integers (``X · scale + (offset − origin)``) so no precision is lost on the way.

Files are read and written in chunks with laspy's reader and writer (never one huge write: laspy issue
352 reports corrupt LAZ from ~60 M-point direct writes), through lazrs, in parallel where available.
Every file written goes through :func:`forestslam.io.atomic.atomic_output`.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Callable, Collection, Iterable, Iterator, Mapping

import laspy
import numba as nb
import numpy as np
from laspy.errors import LaspyException
from laspy.header import GpsTimeType
from laspy.vlrs.known import ExtraBytesVlr, LasZipVlr, WktCoordinateSystemVlr
from numpy.typing import NDArray

from ..errors import InputFormatError, OutputError
from .atomic import atomic_output, write_failure_message
from .timebase import count_outside

__all__ = [
    "CoordinateRangeError",
    "LasInfo",
    "PointBlock",
    "PointScan",
    "check_header_bounds",
    "check_survey_header",
    "iter_point_chunks",
    "read_las_info",
    "read_points",
    "require_gps_time",
    "rewrite_xyz",
    "scan_points",
    "write_points",
]

logger = logging.getLogger(__name__)

Points3 = NDArray[np.float64]  # (n, 3) metres
Times = NDArray[np.float64]  # (n,) seconds

GPS_TIME_TYPES = ("adjusted_standard", "week_seconds")
_GPS_TIME_TYPE_BY_NAME = {"adjusted_standard": GpsTimeType.STANDARD, "week_seconds": GpsTimeType.WEEK_TIME}
_SUFFIXES = (".las", ".laz")
_INT32_MIN, _INT32_MAX = float(np.iinfo(np.int32).min), float(np.iinfo(np.int32).max)
_AXES = "xyz"
_LAYOUT_BYTES = 104  # LAS header up to and including the VLR count, all versions
_LAYOUT_BYTES_14 = 247  # LAS 1.4 header up to and including the EVLR count
_VLR_HEADER_BYTES = 54
_EVLR_HEADER_BYTES = 60
_ORIGIN_ROUNDING_M = 100.0
_CHUNKED_LAZ_COMPRESSORS = (2, 3)  # LASzip point-wise chunked (LAS ≤ 1.3) and layered chunked (1.4)

_Layer = laspy.DecompressionSelection
#: The LAZ 1.4 layer (point formats 6–10) holding each standard dimension. Extra bytes share one layer.
_LAYER_OF_DIMENSION: dict[str, laspy.DecompressionSelection] = {
    **dict.fromkeys(("X", "Y", "return_number", "number_of_returns", "scanner_channel"),
                    _Layer.XY_RETURNS_CHANNEL),
    "Z": _Layer.Z,
    "classification": _Layer.CLASSIFICATION,
    **dict.fromkeys(("synthetic", "key_point", "withheld", "overlap", "scan_direction_flag",
                     "edge_of_flight_line"), _Layer.FLAGS),
    "intensity": _Layer.INTENSITY,
    "scan_angle": _Layer.SCAN_ANGLE,
    "user_data": _Layer.USER_DATA,
    "point_source_id": _Layer.POINT_SOURCE_ID,
    "gps_time": _Layer.GPS_TIME,
    **dict.fromkeys(("red", "green", "blue"), _Layer.RGB),
    "nir": _Layer.NIR,
    **dict.fromkeys(("wavepacket_index", "wavepacket_offset", "wavepacket_size", "return_point_wave_location",
                     "x_t", "y_t", "z_t"), _Layer.WAVEPACKET),
}

try:  # lazrs' own error class; the tuple below still catches it as RuntimeError without this import
    from lazrs import LazrsError as _LazrsError
except ImportError:  # pragma: no cover - lazrs is a dependency
    _LazrsError = RuntimeError

# What laspy/lazrs raise on malformed content. OSError covers unreadable files and short reads.
_READ_ERRORS = (LaspyException, _LazrsError, RuntimeError, ValueError, OSError, EOFError, IndexError,
                OverflowError, struct.error)


def _laz_backends() -> tuple[laspy.LazBackend, ...]:
    """lazrs, multi-threaded first; parallel and serial lazrs give byte-identical points."""
    wanted = (laspy.LazBackend.LazrsParallel, laspy.LazBackend.Lazrs)
    return tuple(b for b in wanted if b.is_available())


def _round_down(xyz_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Floor to a multiple of 100 m: a round origin or offset at the data minimum."""
    return np.floor(xyz_m / _ORIGIN_ROUNDING_M) * _ORIGIN_ROUNDING_M


class CoordinateRangeError(OutputError, ValueError):
    """Coordinates do not fit the LAS int32 range at the file's scale and offset."""


# --- data classes -------------------------------------------------------------------------------


@dataclass(frozen=True)
class LasInfo:
    """What a LAS/LAZ header says, read without touching the points.

    Attributes
    ----------
    path : the file.
    point_count : number of points the header announces.
    version : LAS version, ``"1.2"``, ``"1.4"``, …
    point_format_id : point data record format, 0–10.
    scales, offsets : (3,) the integer-to-metre mapping, ``x = X · scale + offset``.
    mins, maxs : (3,) world bounds in metres from the header.
    dimension_names : every dimension of the point format, extra bytes included.
    has_gps_time : whether points carry ``gps_time``.
    gps_time_type : ``"adjusted_standard"`` (global encoding bit 0 set, GPS time − 1e9 s) or
        ``"week_seconds"``.
    crs_wkt : the WKT of a coordinate-system VLR or EVLR, None when the file has none.
    """

    path: Path
    point_count: int
    version: str
    point_format_id: int
    scales: NDArray[np.float64]
    offsets: NDArray[np.float64]
    mins: NDArray[np.float64]
    maxs: NDArray[np.float64]
    dimension_names: tuple[str, ...]
    has_gps_time: bool
    gps_time_type: str
    crs_wkt: str | None

    def __post_init__(self) -> None:
        for name in ("scales", "offsets", "mins", "maxs"):
            a = np.array(getattr(self, name), dtype=np.float64).reshape(3)
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    def default_origin(self) -> NDArray[np.float64]:
        """A round local origin near the data: the header minimum floored to 100 m, (3,) float64.

        >>> info = LasInfo(Path("a.las"), 0, "1.4", 6, [0.001] * 3, [0.0] * 3,
        ...                [385123.4, 6791234.5, 87.2], [385900.0, 6791900.0, 130.0], (), False,
        ...                "adjusted_standard", None)
        >>> info.default_origin().tolist()
        [385100.0, 6791200.0, 0.0]
        """
        return _round_down(self.mins)


@dataclass(frozen=True)
class PointBlock:
    """A run of consecutive points of one file.

    Attributes
    ----------
    xyz_m : (n, 3) float64 coordinates relative to the local origin (world − origin_m), metres.
    gps_time_s : (n,) float64 GPS time as stored (see :attr:`LasInfo.gps_time_type`), None when the
        file has no ``gps_time`` or it was not asked for (then it was not decompressed either).
    fields : further requested dimensions by name, each (n,) (or (n, k) for array extra bytes); only
        these, the dimensions decompressed besides x, y, z and gps_time.
    start : index in the file of the block's first point.
    """

    xyz_m: Points3
    gps_time_s: Times | None
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    start: int = 0

    def __len__(self) -> int:
        return int(self.xyz_m.shape[0])


# --- reading ------------------------------------------------------------------------------------


@contextlib.contextmanager
def _open_reader(path: Path, selection: laspy.DecompressionSelection | None = None,
                 backends: tuple[laspy.LazBackend, ...] | None = None) -> Iterator[laspy.LasReader]:
    """Open ``path`` with laspy, turning every way it can fail into one InputFormatError.

    ``selection`` limits which LAZ 1.4 layers are decompressed (other files ignore it). A skipped
    layer's dimensions read as plausible garbage, each LAZ chunk's first value repeated, so only the
    dimensions it covers may be used (:func:`_decompression_selection`); ``backends`` replaces the
    default LAZ backends.
    """
    if not path.is_file():
        what = "is a folder, not a file" if path.is_dir() else "does not exist"
        raise InputFormatError(f"point cloud {path} {what}")
    _check_header_layout(path)
    try:
        kwargs = {} if selection is None else {"decompression_selection": selection}
        reader = laspy.open(path, mode="r", laz_backend=backends or _laz_backends(), **kwargs)
    except _READ_ERRORS as exc:
        raise InputFormatError(f"{path} is not a readable LAS/LAZ file: {_reason(exc)}") from None
    except MemoryError:  # a corrupt (E)VLR length asks for gigabytes
        raise InputFormatError(
            f"{path} has a corrupt header: a VLR or EVLR claims an impossible size"
        ) from None
    with reader:
        _check_header_values(path, reader.header)
        _check_uncompressed_size(path, reader.header)
        yield reader


def _check_header_layout(path: Path) -> None:
    """Refuse a header whose VLR or EVLR counts cannot fit in the file.

    laspy would otherwise try to parse millions of records from a corrupt count (minutes, or a
    MemoryError). Other defects (signature, sizes) are left to laspy, whose messages are clear.
    """
    try:
        with path.open("rb") as f:
            start = f.read(_LAYOUT_BYTES_14)
    except OSError as exc:
        raise InputFormatError(f"cannot read {path}: {exc.strerror or exc}") from None
    if len(start) < _LAYOUT_BYTES or start[:4] != b"LASF":
        return
    file_bytes = path.stat().st_size
    header_size, offset_to_points, vlr_count = struct.unpack_from("<HII", start, 94)
    if vlr_count * _VLR_HEADER_BYTES > offset_to_points - header_size:
        raise InputFormatError(
            f"{path} has a corrupt header: {vlr_count:,} VLRs cannot fit in the "
            f"{max(offset_to_points - header_size, 0):,} bytes before the points"
        )
    if start[24:26] < b"\x01\x04" or len(start) < _LAYOUT_BYTES_14:
        return
    evlr_start, evlr_count = struct.unpack_from("<QI", start, 235)
    if evlr_count and evlr_start < offset_to_points:
        raise InputFormatError(
            f"{path} has a corrupt header: its EVLRs would start at byte {evlr_start:,}, "
            f"before the points at byte {offset_to_points:,}"
        )
    if evlr_count and evlr_start >= file_bytes:
        raise InputFormatError(
            f"{path} is truncated: its EVLRs should start at byte {evlr_start:,}, the file has {file_bytes:,}"
        )
    if evlr_count and evlr_count * _EVLR_HEADER_BYTES > file_bytes - evlr_start:
        raise InputFormatError(
            f"{path} has a corrupt header: {evlr_count:,} EVLRs cannot fit in the "
            f"{file_bytes - evlr_start:,} bytes after byte {evlr_start:,}"
        )


def _check_header_values(path: Path, header: laspy.LasHeader) -> None:
    """Scales must be finite and non-zero, offsets finite, else every coordinate is garbage."""
    scales, offsets = np.asarray(header.scales), np.asarray(header.offsets)
    if not (np.all(np.isfinite(scales)) and np.all(scales != 0) and np.all(np.isfinite(offsets))):
        raise InputFormatError(
            f"{path} has a corrupt header: scales {scales.tolist()}, offsets {offsets.tolist()}"
        )


def _reason(exc: BaseException) -> str:
    """The part of a library error worth showing, never empty."""
    return str(exc).strip() or type(exc).__name__


def _check_uncompressed_size(path: Path, header: laspy.LasHeader) -> None:
    """A LAS file must hold all the point records its header announces."""
    if header.are_points_compressed:
        _check_laz_chunk_table(path, header)
        return  # LAZ sizes are unknown before decompression; _read_chunk catches short LAZ data
    point_size = header.point_format.size
    available = (path.stat().st_size - header.offset_to_point_data) // point_size
    if available < header.point_count:
        raise InputFormatError(
            f"{path} is truncated: header says {header.point_count:,} points, "
            f"only {max(available, 0):,} could be read; copy or export the file again"
        )


def _check_laz_chunk_table(path: Path, header: laspy.LasHeader) -> None:
    """A chunked LAZ file must reach its chunk table, at its end; a cut-short one fails here, not mid-run.

    A copy, download or export that stopped leaves such files; two numbers show it instead of minutes
    of decompression. The table's offset is the first 8 bytes of the point data, or, when a streaming
    writer left -1 there, the file's last 8 bytes (LASzip specification).
    """
    laszip = next((v for v in header.vlrs if isinstance(v, LasZipVlr)), None)
    if laszip is None or len(laszip.record_data) < 2:
        return
    if struct.unpack_from("<H", laszip.record_data, 0)[0] not in _CHUNKED_LAZ_COMPRESSORS:
        return  # point-wise LAZ 1.0 has no chunk table
    file_bytes = path.stat().st_size
    first_point = header.offset_to_point_data
    try:
        with path.open("rb") as f:
            f.seek(first_point)
            raw = f.read(8)
            offset = struct.unpack("<q", raw)[0] if len(raw) == 8 else None
            if offset == -1 and file_bytes >= first_point + 16:
                f.seek(file_bytes - 8)
                offset = struct.unpack("<q", f.read(8))[0]
    except OSError as exc:
        raise InputFormatError(f"cannot read {path}: {exc.strerror or exc}") from None
    if offset is None:
        raise InputFormatError(
            f"{path} is truncated: it ends at byte {file_bytes:,}, before its point data at byte {first_point:,}; "
            f"copy or export the file again"
        )
    if header.point_count and not first_point + 8 <= offset <= file_bytes - 8:
        raise InputFormatError(
            f"{path} is truncated: its LAZ chunk table should start at byte {offset:,} but the file ends at "
            f"byte {file_bytes:,}, so the end of its {header.point_count:,} points is missing; copy or export "
            f"the file again"
        )


def _header_info(path: Path, header: laspy.LasHeader) -> LasInfo:
    names = tuple(header.point_format.dimension_names)
    gps_type = header.global_encoding.gps_time_type
    return LasInfo(
        path=path,
        point_count=int(header.point_count),
        version=str(header.version),
        point_format_id=int(header.point_format.id),
        scales=header.scales,
        offsets=header.offsets,
        mins=header.mins,
        maxs=header.maxs,
        dimension_names=names,
        has_gps_time="gps_time" in names,
        gps_time_type="adjusted_standard" if gps_type == GpsTimeType.STANDARD else "week_seconds",
        crs_wkt=_find_crs_wkt(header),
    )


def _find_crs_wkt(header: laspy.LasHeader) -> str | None:
    """WKT of the first coordinate-system VLR, then EVLR; None without one."""
    records = list(header.vlrs) + list(header.evlrs or [])
    for vlr in records:
        if isinstance(vlr, WktCoordinateSystemVlr) and vlr.string:
            return vlr.string
    return None


def read_las_info(path: str | os.PathLike) -> LasInfo:
    """Header facts of a LAS/LAZ file, without reading its points.

    Parameters
    ----------
    path : a ``.las`` or ``.laz`` file.

    Returns
    -------
    LasInfo

    Raises
    ------
    InputFormatError
        When the file is missing, is not LAS/LAZ, or an uncompressed file is shorter than its header says.
    """
    path = Path(path)
    with _open_reader(path) as reader:
        return _header_info(path, reader.header)


def _check_fields(path: Path, header: laspy.LasHeader, fields: tuple[str, ...]) -> tuple[str, ...]:
    fields = tuple(fields)
    available = tuple(header.point_format.dimension_names)
    unknown = [f for f in fields if f not in available]
    if unknown:
        raise InputFormatError(
            f"{path} has no dimension {', '.join(map(repr, unknown))}; available: {', '.join(available)}"
        )
    return fields


def _decompression_selection(names: Iterable[str],
                             extra_names: Collection[str] = ()) -> laspy.DecompressionSelection:
    """The LAZ 1.4 layers that hold the dimensions ``names`` (X, Y and the return numbers always).

    ``extra_names`` are the file's extra-bytes dimensions; a name of neither kind selects every layer.
    Only the dimensions of the layers selected may be read: the others hold each chunk's first value.

    >>> sel = _decompression_selection(("X", "Y", "Z", "gps_time"))
    >>> [sel.is_set(layer) for layer in (_Layer.Z, _Layer.GPS_TIME, _Layer.INTENSITY)]
    [True, True, False]
    """
    selection = laspy.DecompressionSelection.base()
    for name in names:
        if name in extra_names:
            selection |= _Layer.ALL_EXTRA_BYTES
        elif name in _LAYER_OF_DIMENSION:
            selection |= _LAYER_OF_DIMENSION[name]
        else:
            return laspy.DecompressionSelection.all()
    return selection


def _selection_for(header: laspy.LasHeader, fields: tuple[str, ...],
                   gps_time: bool) -> laspy.DecompressionSelection:
    """What a :class:`PointBlock` with ``fields`` (and gps_time when asked) needs decompressed."""
    names = ("X", "Y", "Z", *(("gps_time",) if gps_time else ()), *fields)
    return _decompression_selection(names, tuple(header.point_format.extra_dimension_names))


def _resolve_origin(header: laspy.LasHeader, origin_m) -> NDArray[np.float64]:
    if origin_m is None:
        return _round_down(np.asarray(header.mins, dtype=np.float64))
    origin = np.asarray(origin_m, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(origin)):
        raise ValueError(f"origin_m must be finite, got {origin.tolist()}")
    return origin


def _read_chunk(reader: laspy.LasReader, path: Path, n_wanted: int) -> laspy.ScaleAwarePointRecord:
    """The next ``n_wanted`` points, or InputFormatError when the file holds fewer or cannot decode."""
    n_done, n_total = reader.points_read, reader.header.point_count
    try:
        points = reader.read_points(n_wanted)
    except _READ_ERRORS as exc:
        raise InputFormatError(
            f"{path} is truncated or corrupt: header says {n_total:,} points, reading failed after "
            f"{n_done:,} ({_reason(exc)}); copy or export the file again"
        ) from None
    except MemoryError:
        gigabytes = n_wanted * reader.header.point_format.size / 1e9
        raise InputFormatError(
            f"{path}: {n_wanted:,} points ({gigabytes:.1f} GB) do not fit in memory; the header's point "
            f"count may be corrupt, or read the file in chunks"
        ) from None
    if len(points) < n_wanted:
        raise InputFormatError(
            f"{path} is truncated: header says {n_total:,} points, "
            f"only {n_done + len(points):,} could be read; copy or export the file again"
        )
    return points


def _local_xyz(points: laspy.ScaleAwarePointRecord, header: laspy.LasHeader, origin_m) -> Points3:
    """(n, 3) float64 local coordinates from the stored integers: X · scale + (offset − origin)."""
    xyz = np.empty((len(points), 3), dtype=np.float64)
    shift = np.asarray(header.offsets, dtype=np.float64) - origin_m
    _scale_counts(_xyz_fields(points), np.asarray(header.scales, dtype=np.float64), shift, xyz)
    return xyz


def _xyz_fields(points: laspy.ScaleAwarePointRecord) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Views of the record's X, Y, Z int32 fields: writing into them changes the record."""
    return points.array["X"], points.array["Y"], points.array["Z"]


@nb.njit(cache=True, nogil=True)
def _scale_counts(counts, scales, shift_m, out):  # pragma: no cover - numba
    """out[k, i] = counts[i][k] · scales[i] + shift_m[i], one pass over the strided record fields."""
    for k in range(out.shape[0]):
        for i in range(3):
            out[k, i] = counts[i][k] * scales[i] + shift_m[i]


@nb.njit(cache=True, nogil=True)
def _store_counts(xyz_m, shift_m, scales, counts) -> bool:  # pragma: no cover - numba
    """counts[i][k] = rint((xyz_m[k, i] + shift_m[i]) / scales[i]) as int32, the float operations of
    :func:`_integers_from_shifted`; False as soon as one is not finite or does not fit int32."""
    for k in range(xyz_m.shape[0]):
        for i in range(3):
            v = np.rint((xyz_m[k, i] + shift_m[i]) / scales[i])
            if not (v >= _INT32_MIN and v <= _INT32_MAX):  # NaN fails too
                return False
            counts[i][k] = np.int32(v)
    return True


def _block(
    points: laspy.ScaleAwarePointRecord, header: laspy.LasHeader, origin_m: NDArray[np.float64],
    fields: tuple[str, ...], start: int, gps_time: bool,
) -> PointBlock:
    """The block of a record, with only x, y, z, ``fields`` and (when ``gps_time``) the times: exactly
    what :func:`_selection_for` decompressed, so a skipped layer's stale values never leave this module."""
    has_time = gps_time and "gps_time" in points.array.dtype.names
    # Copies, so a block does not pin the whole structured chunk in memory.
    gps_time_s = np.array(points.array["gps_time"], dtype=np.float64) if has_time else None
    values = {name: np.array(points[name]) for name in fields}
    return PointBlock(_local_xyz(points, header, origin_m), gps_time_s, values, start)


def _iter_records(reader: laspy.LasReader, path: Path, chunk_points: int):
    """(start, record) for consecutive chunks of at most ``chunk_points`` points."""
    total = reader.header.point_count
    while reader.points_read < total:
        start = reader.points_read
        yield start, _read_chunk(reader, path, min(chunk_points, total - start))


def _check_chunk_points(chunk_points: int) -> int:
    chunk_points = int(chunk_points)
    if chunk_points < 1:
        raise ValueError(f"chunk_points must be at least 1, got {chunk_points}")
    return chunk_points


def iter_point_chunks(
    path: str | os.PathLike,
    chunk_points: int,
    origin_m=None,
    fields: tuple[str, ...] = (),
    *,
    gps_time: bool = True,
) -> Iterator[PointBlock]:
    """Stream a LAS/LAZ file as consecutive blocks of at most ``chunk_points`` points.

    Only what is asked for is decompressed: x, y, z, ``fields`` and, with ``gps_time``, the times
    (LAZ 1.4 point formats 6–10 store these in separate layers; other files are read whole).

    Parameters
    ----------
    path : a ``.las`` or ``.laz`` file.
    chunk_points : maximum points per block; memory stays bounded by it.
    origin_m : (3,) local origin in world metres; default :meth:`LasInfo.default_origin`.
    fields : further dimensions to return in :attr:`PointBlock.fields`, e.g. ``("intensity",)``.
    gps_time : read ``gps_time`` (when the file stores it); False leaves every block's
        ``gps_time_s`` None and skips its decompression.

    Yields
    ------
    PointBlock
        ``xyz_m`` relative to ``origin_m``; ``start`` counts points from the file's beginning.

    Raises
    ------
    InputFormatError
        Missing, non-LAS, truncated or undecodable file; a requested field the file lacks.
    """
    path = Path(path)
    chunk_points = _check_chunk_points(chunk_points)
    # Check the file and the fields now, so a bad call fails here and not at the first next().
    fields, origin, selection = _plan_read(path, origin_m, fields, gps_time)
    return _iter_blocks(path, chunk_points, origin, fields, gps_time, selection)


def _plan_read(path: Path, origin_m, fields: tuple[str, ...],
               gps_time: bool) -> tuple[tuple[str, ...], NDArray[np.float64], laspy.DecompressionSelection]:
    """(fields, origin, selection) of a read, from the header; a bad file or field fails here."""
    with _open_reader(path) as reader:
        fields = _check_fields(path, reader.header, fields)
        return fields, _resolve_origin(reader.header, origin_m), _selection_for(reader.header, fields, gps_time)


def _iter_blocks(path: Path, chunk_points: int, origin_m, fields: tuple[str, ...], gps_time: bool,
                 selection: laspy.DecompressionSelection) -> Iterator[PointBlock]:
    with _open_reader(path, selection) as reader:
        for start, points in _iter_records(reader, path, chunk_points):
            yield _block(points, reader.header, origin_m, fields, start, gps_time)


def read_points(path: str | os.PathLike, origin_m=None, fields: tuple[str, ...] = (), *,
                gps_time: bool = True) -> PointBlock:
    """Read a whole LAS/LAZ file into one :class:`PointBlock` (see :func:`iter_point_chunks`).

    Parameters
    ----------
    path : a ``.las`` or ``.laz`` file.
    origin_m : (3,) local origin in world metres; default :meth:`LasInfo.default_origin`.
    fields : further dimensions to return, e.g. ``("intensity", "classification")``.
    gps_time : read ``gps_time`` (when the file stores it); False leaves ``gps_time_s`` None.

    Returns
    -------
    PointBlock
        ``start == 0``; ``xyz_m`` (n, 3) relative to ``origin_m``.
    """
    path = Path(path)
    fields, origin, selection = _plan_read(path, origin_m, fields, gps_time)
    with _open_reader(path, selection) as reader:
        points = _read_chunk(reader, path, reader.header.point_count)
        return _block(points, reader.header, origin, fields, 0, gps_time)


# --- writing ------------------------------------------------------------------------------------


def _check_output_suffix(path: Path) -> bool:
    """True for LAZ, False for LAS; OutputError for anything else."""
    suffix = path.suffix.lower()
    if suffix not in _SUFFIXES:
        raise OutputError(f"cannot write {path}: a point cloud must end in .las or .laz, not {suffix!r}")
    return suffix == ".laz"


def _integers_from_shifted(xyz_rel_offset_m, scales, offsets, path: Path, what: str) -> NDArray[np.int32]:
    """(n, 3) int32 counts round((xyz − offset) / scale); CoordinateRangeError naming what does not fit.

    ``what`` prefixes the axis name in the message: ``"new "`` gives "new y" for rewritten points.
    """
    scales = np.asarray(scales, dtype=np.float64)
    offsets = np.asarray(offsets, dtype=np.float64)
    counts = np.rint(xyz_rel_offset_m / scales)
    bad = ~np.isfinite(counts) | (counts < _INT32_MIN) | (counts > _INT32_MAX)
    if bad.any():
        problems = []
        for i in np.flatnonzero(bad.any(axis=0)):
            lo, hi = offsets[i] + scales[i] * _INT32_MIN, offsets[i] + scales[i] * _INT32_MAX
            problems.append(
                f"{int(bad[:, i].sum()):,} of {len(counts):,} points have {what}{_AXES[i]} outside "
                f"{lo:.3f}…{hi:.3f} m (scale {scales[i]:g}, offset {offsets[i]:.3f})"
            )
        raise CoordinateRangeError(
            f"cannot write {path}: {'; '.join(problems)}; LAS stores coordinates as int32 counts of the "
            f"scale from the offset"
        )
    return counts.astype(np.int32)


def _default_offsets(xyz_world_m: Points3, scales) -> NDArray[np.float64]:
    """A round offset near the data minimum, or near its centre when the extent needs both halves of int32."""
    if len(xyz_world_m) == 0:
        return np.zeros(3)
    lo, hi = xyz_world_m.min(axis=0), xyz_world_m.max(axis=0)
    offsets = _round_down(lo)
    too_far = (hi - offsets) / np.asarray(scales, dtype=np.float64) > _INT32_MAX
    centre = np.round((lo + hi) / 2 / _ORIGIN_ROUNDING_M) * _ORIGIN_ROUNDING_M
    return np.where(too_far, centre, offsets)


def _new_header(
    version: str, point_format_id: int, scales, offsets, gps_time_type: str, crs_wkt: str | None,
    system_identifier: str, generating_software: str,
) -> laspy.LasHeader:
    try:
        header = laspy.LasHeader(version=version, point_format=int(point_format_id))
    except LaspyException as exc:
        raise ValueError(
            f"cannot combine LAS version {version} with point format {point_format_id}: {exc}"
        ) from None
    if gps_time_type not in _GPS_TIME_TYPE_BY_NAME:
        raise ValueError(f"gps_time_type must be one of {GPS_TIME_TYPES}, got {gps_time_type!r}")
    header.global_encoding.gps_time_type = _GPS_TIME_TYPE_BY_NAME[gps_time_type]
    header.scales = np.asarray(scales, dtype=np.float64).reshape(3)
    header.offsets = np.asarray(offsets, dtype=np.float64).reshape(3)
    header.system_identifier = system_identifier
    header.generating_software = generating_software
    if crs_wkt:
        header.vlrs.append(WktCoordinateSystemVlr(crs_wkt))
        # The WKT bit only exists from LAS 1.4 on (reserved before), where it is mandatory for PF 6–10.
        if header.version.minor >= 4:
            header.global_encoding.wkt = True
    return header


def _check_write_arrays(
    header: laspy.LasHeader, xyz: Points3, gps_time_s, fields: Mapping[str, np.ndarray]
) -> tuple[Times | None, dict[str, np.ndarray]]:
    n = xyz.shape[0]
    names = tuple(header.point_format.dimension_names)
    if "gps_time" in names:
        if gps_time_s is None:
            raise ValueError(f"point format {header.point_format.id} stores gps_time; pass gps_time_s")
        gps_time_s = np.asarray(gps_time_s, dtype=np.float64)
        if gps_time_s.shape != (n,):
            raise ValueError(f"gps_time_s must have shape ({n},), got {gps_time_s.shape}")
    elif gps_time_s is not None:
        raise ValueError(f"point format {header.point_format.id} has no gps_time; pass gps_time_s=None")
    arrays = {}
    for name, values in fields.items():
        if name in ("X", "Y", "Z", "x", "y", "z", "gps_time") or name not in names:
            settable = [d for d in names if d not in ("X", "Y", "Z", "gps_time")]
            raise ValueError(f"cannot set field {name!r} for point format {header.point_format.id}; "
                             f"settable: {', '.join(settable)}")
        values = np.asarray(values)
        if values.shape[0] != n:
            raise ValueError(f"field {name!r} has {values.shape[0]} values for {n} points")
        arrays[name] = values
    return gps_time_s, arrays


def _open_output_file(tmp: Path) -> BinaryIO:
    """The temporary output file, opened for binary writing (one place, so tests can fill the disk)."""
    return open(tmp, "wb")


class _WatchedStream:
    """A binary output file that keeps the OSError of a failed write.

    lazrs reports a failed write only as "Failed to call write"; the kept error (a full disk, a lost
    network share) gives the message its reason and remedy.
    """

    def __init__(self, f: BinaryIO) -> None:
        self._f = f
        self.error: OSError | None = None

    def write(self, data) -> int:
        try:
            return self._f.write(data)
        except OSError as exc:
            self.error = exc
            raise

    def __getattr__(self, name: str):
        return getattr(self._f, name)


def _close_quietly(stream: _WatchedStream) -> None:
    """Drop the file handle of an output being abandoned; a second failure (the disk is still full) is moot."""
    with contextlib.suppress(Exception):
        stream.close()


@contextlib.contextmanager
def _open_writer(tmp: Path, header: laspy.LasHeader, compress: bool, path: Path) -> Iterator[laspy.LasWriter]:
    """laspy writer on the temporary file ``tmp`` that becomes ``path``, finished only on success.

    On any failure or interrupt the handle is closed without finishing the file (the surrounding
    :func:`atomic_output` removes it); laspy, lazrs and OS write failures become one OutputError.
    """
    stream = _WatchedStream(_open_output_file(tmp))
    try:
        # The temporary name ends in .partial, so compression is chosen from the final name, explicitly.
        writer = laspy.open(stream, mode="w", header=header, do_compress=compress, laz_backend=_laz_backends(),
                            closefd=True)
    except BaseException as exc:
        _close_quietly(stream)
        if isinstance(exc, (LaspyException, _LazrsError, OSError)):
            raise OutputError(f"cannot start writing {path}: {_write_reason(path, exc, stream.error)}") from None
        raise
    try:
        yield writer
        writer.close()  # flushes the last chunk, the chunk table and the final header
    except (LaspyException, _LazrsError, OSError) as exc:
        _close_quietly(stream)
        raise OutputError(_write_reason(path, exc, stream.error)) from None
    except BaseException:
        _close_quietly(stream)
        raise


def _write_reason(path: Path, exc: BaseException, os_error: OSError | None) -> str:
    """The message for a failed write: the OS's reason when there is one, else the library's."""
    cause = os_error if os_error is not None else exc
    if isinstance(cause, OSError):
        return write_failure_message(path, cause)
    return f"writing points to {path} failed: {_reason(exc)} (the partial file was removed)"


def _write_record(writer: laspy.LasWriter, points, path: Path) -> None:
    """Write one chunk (errors are turned into messages by :func:`_open_writer`)."""
    writer.write_points(points)


def write_points(
    path: str | os.PathLike,
    xyz_world_m: Points3,
    *,
    gps_time_s: Times | None,
    gps_time_type: str = "adjusted_standard",
    point_format_id: int = 6,
    version: str = "1.4",
    scales=(0.001, 0.001, 0.001),
    offsets=None,
    crs_wkt: str | None = None,
    fields: Mapping[str, np.ndarray] | None = None,
    extra_fields: Mapping[str, np.ndarray] | None = None,
    chunk_points: int = 2_000_000,
    system_identifier: str = "forestslam simulate",
    generating_software: str = "forestslam",
) -> None:
    """Create a new LAS or LAZ file (by suffix) from arrays, written in chunks.

    Parameters
    ----------
    path : output ``.las`` or ``.laz``; it appears only once complete.
    xyz_world_m : (n, 3) float64 WORLD coordinates in metres (not local).
    gps_time_s : (n,) float64 times in the base ``gps_time_type`` names; None for point formats 0 and 2.
    gps_time_type : ``"adjusted_standard"`` (sets global-encoding bit 0) or ``"week_seconds"``.
    point_format_id, version : LAS point format and version, e.g. 6 and ``"1.4"``, 3 and ``"1.2"``.
    scales : (3,) metres per stored integer.
    offsets : (3,) world metres; default a round number (100 m) at the data minimum.
    crs_wkt : when given, a WKT coordinate-system VLR is added (and the 1.4 WKT global-encoding bit set).
    fields : standard dimensions by name, each (n,), e.g. ``intensity``, ``return_number``,
        ``classification``, ``scan_angle``, ``user_data``, ``point_source_id``; unset ones are zero.
    extra_fields : new extra-bytes dimensions by name, each (n,); the type is the array's dtype.
    chunk_points : points per write call.
    system_identifier, generating_software : header strings (32 bytes at most).

    Raises
    ------
    CoordinateRangeError
        (an OutputError and a ValueError) when coordinates do not fit int32 at ``scales``/``offsets``.
    OutputError
        Bad suffix, missing folder, write failure.
    ValueError
        Inconsistent arrays, version/format combination or field names.
    """
    path = Path(path)
    compress = _check_output_suffix(path)
    chunk_points = _check_chunk_points(chunk_points)
    xyz = np.asarray(xyz_world_m, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz_world_m must have shape (n, 3), got {xyz.shape}")
    offsets = _default_offsets(xyz, scales) if offsets is None else offsets
    header = _new_header(version, point_format_id, scales, offsets, gps_time_type, crs_wkt,
                         system_identifier, generating_software)
    for name, values in (extra_fields or {}).items():
        if name in header.point_format.dimension_names:
            raise ValueError(f"extra field {name!r} clashes with a dimension of point format {point_format_id}")
        header.add_extra_dim(laspy.ExtraBytesParams(name=name, type=np.asarray(values).dtype))
    gps_time_s, arrays = _check_write_arrays(header, xyz, gps_time_s, {**(fields or {}), **(extra_fields or {})})
    counts = _integers_from_shifted(xyz - header.offsets, header.scales, header.offsets, path, "")

    with atomic_output(path) as tmp, _open_writer(tmp, header, compress, path) as writer:
        for start in range(0, len(xyz), chunk_points):
            stop = min(start + chunk_points, len(xyz))
            points = laspy.ScaleAwarePointRecord.zeros(stop - start, header=header)
            for i, name in enumerate("XYZ"):
                points.array[name] = counts[start:stop, i]
            if gps_time_s is not None:
                points.array["gps_time"] = gps_time_s[start:stop]
            for name, values in arrays.items():
                points[name] = values[start:stop]
            _write_record(writer, points, path)
    logger.debug("wrote %d points to %s", len(xyz), path)


def rewrite_xyz(
    src_path: str | os.PathLike,
    dst_path: str | os.PathLike,
    new_xyz: Callable[[PointBlock], Points3],
    *,
    origin_m,
    chunk_points: int = 2_000_000,
    fields: tuple[str, ...] = (),
    progress: Callable[[int], None] | None = None,
) -> int:
    """Copy a LAS/LAZ file chunk by chunk, replacing only its coordinates.

    Everything else is kept: header (version, point format, scales, offsets, global encoding, system
    identifier, generating software, creation date, file source id, GUID), every other dimension
    byte for byte, all VLRs and EVLRs. The header bounds follow the new coordinates. Compression
    follows the suffix of ``dst_path``.

    Parameters
    ----------
    src_path : the input ``.las``/``.laz``.
    dst_path : the output ``.las``/``.laz``; must not be ``src_path``; appears only once complete.
    new_xyz : called with each :class:`PointBlock` (``xyz_m`` relative to ``origin_m``, the block's
        ``gps_time_s`` and requested ``fields``); returns its (n, 3) new LOCAL coordinates, metres,
        same origin.
    origin_m : (3,) local origin in world metres.
    chunk_points : points per chunk; memory stays bounded by it.
    fields : further dimensions to hand to ``new_xyz``.
    progress : called with the number of points done after each chunk.

    Returns
    -------
    int
        Number of points written.

    Raises
    ------
    InputFormatError
        The source is missing, not LAS/LAZ, truncated, or lacks a requested field.
    OutputError
        ``dst_path`` is the source or cannot be written; a new coordinate does not fit the int32
        range at the source's scale and offset (:class:`CoordinateRangeError`).
    """
    src, dst = Path(src_path), Path(dst_path)
    compress = _check_output_suffix(dst)
    chunk_points = _check_chunk_points(chunk_points)
    with _open_reader(src) as reader:  # no selection: every byte but X, Y, Z is copied, so all are decoded
        header = reader.header
        fields = _check_fields(src, header, fields)
        origin = _resolve_origin(header, origin_m)
        if header.global_encoding.waveform_data_packets_internal:
            raise OutputError(
                f"cannot rewrite {src}: waveform data stored inside the file is not supported"
            )
        # Source extra-bytes VLR before the writer resets its statistics fields (restored at the end).
        extra_bytes_vlrs = copy.deepcopy(header.vlrs.get("ExtraBytesVlr"))
        scales = np.asarray(header.scales, dtype=np.float64)
        shift_m = origin - np.asarray(header.offsets, dtype=np.float64)  # local → relative to offset
        done = 0
        with atomic_output(dst, protect=(src,)) as tmp, _open_writer(tmp, header, compress, dst) as writer:
            for start, points in _iter_records(reader, src, chunk_points):
                block = _block(points, header, origin, fields, start, gps_time=True)
                xyz_new = np.asarray(new_xyz(block), dtype=np.float64)
                if xyz_new.shape != block.xyz_m.shape:
                    raise ValueError(
                        f"new_xyz returned shape {xyz_new.shape} for a block of shape {block.xyz_m.shape}"
                    )
                # Straight into the record; the numpy path only to name what does not fit (it raises).
                if not _store_counts(xyz_new, shift_m, scales, _xyz_fields(points)):
                    counts = _integers_from_shifted(xyz_new + shift_m, scales, header.offsets, dst, "new ")
                    for i, name in enumerate("XYZ"):
                        points.array[name] = counts[:, i]
                _write_record(writer, points, dst)
                done += len(points)
                if progress is not None:
                    progress(done)
            _restore_extra_bytes_vlr(writer.header, extra_bytes_vlrs)
            if header.version.minor >= 4 and header.evlrs:
                writer.write_evlrs(header.evlrs)
    logger.debug("rewrote %d points of %s into %s", done, src, dst)
    return done


def _restore_extra_bytes_vlr(writer_header: laspy.LasHeader, source_vlrs: list) -> None:
    """Put the source's extra-bytes VLR back, byte for byte.

    The writer resets and regrows its min/max fields, even unused ones; the extra dimensions are
    copied unchanged, so the source's record is the right one and keeps the VLR identical.
    """
    if not source_vlrs:
        return
    vlrs = writer_header.vlrs
    for i, vlr in enumerate(vlrs):
        if isinstance(vlr, ExtraBytesVlr):
            vlrs[i] = source_vlrs[0]
            return


# --- checks of a survey cloud -----------------------------------------------------------------------

#: Point formats that store gps_time, for messages.
GPS_TIME_POINT_FORMATS = (1, 3, 4, 5, 6, 7, 8, 9, 10)
FULL_SCAN_MAX_POINTS = 5_000_000  # clouds up to this size are scanned whole (about 2 s), larger ones sampled
SCAN_WINDOWS = 64  # ... in this many windows spread over the file, the first and the last included
SCAN_WINDOW_POINTS = 8_192
_STALE_BOUNDS_TOLERANCE_M = 1.0


def require_gps_time(info: LasInfo) -> None:
    """InputFormatError unless the cloud has points and a gps_time for each (the correction needs both)."""
    if info.point_count == 0:
        raise InputFormatError(f"{info.path} holds no points (its header counts 0); check that the export "
                               f"finished, or choose the survey file that holds the scan")
    if not info.has_gps_time:
        formats = ", ".join(map(str, GPS_TIME_POINT_FORMATS[:5]))
        raise InputFormatError(
            f"{info.path} has no gps_time (LAS point format {info.point_format_id} stores none), but the "
            f"correction needs a time for every point; export the cloud again with a point format that keeps "
            f"GPS time ({formats}, …)"
        )


def check_header_bounds(info: LasInfo) -> None:
    """InputFormatError unless the header's bounds are finite, ordered and storable at its scale and offset.

    A cloud's local origin comes from these bounds, so garbage here would move every coordinate.
    """
    if info.point_count == 0:
        return
    for i, axis in enumerate(_AXES):
        lo, hi = float(info.mins[i]), float(info.maxs[i])
        where = f"{info.path} has a corrupt header: its {axis} bounds"
        if not (np.isfinite(lo) and np.isfinite(hi)):
            raise InputFormatError(f"{where} are {lo}…{hi} m, which is not finite; repair the header (e.g. "
                                   f"recompute its bounds with lasinfo -repair_bb or PDAL) or export the cloud again")
        if lo > hi:
            raise InputFormatError(f"{where} run from {lo:.3f} m down to {hi:.3f} m (minimum above maximum); "
                                   f"repair the header (e.g. lasinfo -repair_bb) or export the cloud again")
        scale, offset = float(info.scales[i]), float(info.offsets[i])
        ends = sorted((offset + scale * _INT32_MIN, offset + scale * _INT32_MAX))
        margin = abs(scale)
        if lo < ends[0] - margin or hi > ends[1] + margin:
            raise InputFormatError(
                f"{where} {lo:.3f}…{hi:.3f} m cannot hold stored coordinates, which at scale {scale:g} and "
                f"offset {offset:.3f} m span only {ends[0]:.3f}…{ends[1]:.3f} m; repair the header (e.g. "
                f"lasinfo -repair_bb) or export the cloud again"
            )


def check_survey_header(info: LasInfo) -> None:
    """All header checks a survey cloud must pass: points, gps_time, sane bounds (:class:`InputFormatError`)."""
    require_gps_time(info)
    check_header_bounds(info)


@dataclass(frozen=True)
class PointScan:
    """What one look at a cloud's points found.

    Attributes
    ----------
    path : the file.
    exact : True when every point was read; False when only :data:`SCAN_WINDOWS` windows spread over
        the file were (files above :data:`FULL_SCAN_MAX_POINTS` points).
    point_count, points_read : points in the file, points looked at.
    time_span_s : (min, max) of the finite gps_time values read, seconds as stored; None when none is.
    n_nonfinite_time : points read whose gps_time is NaN or infinite.
    first_nonfinite_index : file index of the first such point, -1 without one.
    n_outside_span : points read whose finite gps_time lies outside ``span_s``; None without ``span_s``.
    xyz_min_m, xyz_max_m : (3,) world bounds of the points read, metres.
    origin_m : (3,) the local origin of ``sample_xyz_m`` (:meth:`LasInfo.default_origin`).
    sample_xyz_m : (k, 3) local coordinates of up to ``sample_points`` points read, spread evenly.
    sample_gps_time_s : (k,) their gps_time, seconds.
    """

    path: Path
    exact: bool
    point_count: int
    points_read: int
    time_span_s: tuple[float, float] | None
    n_nonfinite_time: int
    first_nonfinite_index: int
    n_outside_span: int | None
    xyz_min_m: NDArray[np.float64]
    xyz_max_m: NDArray[np.float64]
    origin_m: NDArray[np.float64]
    sample_xyz_m: Points3
    sample_gps_time_s: Times

    def stale_bounds(self, info: LasInfo, tolerance_m: float = _STALE_BOUNDS_TOLERANCE_M) -> list[str]:
        """Axes on which points read lie more than ``tolerance_m`` outside the header's bounds."""
        if self.points_read == 0:
            return []
        low = self.xyz_min_m < info.mins - tolerance_m
        high = self.xyz_max_m > info.maxs + tolerance_m
        return [_AXES[i] for i in np.flatnonzero(low | high)]


def scan_points(
    path: str | os.PathLike,
    *,
    span_s: tuple[float, float] | None = None,
    chunk_points: int = 2_000_000,
    full_scan_max_points: int = FULL_SCAN_MAX_POINTS,
    sample_points: int = 20_000,
) -> PointScan:
    """Read a cloud's times and coordinates once, to check them before long work starts.

    Files of at most ``full_scan_max_points`` points are read whole (which also proves a LAZ file
    decodes to the end); larger ones in :data:`SCAN_WINDOWS` windows of :data:`SCAN_WINDOW_POINTS`,
    the last one at the file's end. Only x, y, z and gps_time are decompressed.

    Parameters
    ----------
    path : a ``.las`` or ``.laz`` file with gps_time.
    span_s : (start, end) seconds; points whose time lies outside are counted.
    chunk_points : points per read when reading whole.
    sample_points : size of the evenly spread sample kept.

    Raises
    ------
    InputFormatError
        The file is missing, not LAS/LAZ, truncated or undecodable, or has no gps_time.
    """
    path = Path(path)
    chunk_points = _check_chunk_points(chunk_points)
    selection = _decompression_selection(("X", "Y", "Z", "gps_time"))  # all _ScanAccumulator reads
    exact = read_las_info(path).point_count <= full_scan_max_points
    # Seeking is about twice as fast with the single-threaded decompressor; reading whole, threads win.
    serial = tuple(b for b in _laz_backends() if b == laspy.LazBackend.Lazrs)
    with _open_reader(path, selection, None if exact else serial) as reader:
        header = reader.header
        if "gps_time" not in header.point_format.dimension_names:
            require_gps_time(_header_info(path, header))
        n = int(header.point_count)
        if exact:
            windows = [(start, min(chunk_points, n - start)) for start in range(0, n, chunk_points)]
        else:
            width = min(SCAN_WINDOW_POINTS, n)
            starts = np.unique(np.linspace(0, n - width, SCAN_WINDOWS).astype(np.int64))
            windows = [(int(s), width) for s in starts]
        to_read = sum(count for _, count in windows)
        stride = max(1, to_read // max(1, sample_points))
        acc = _ScanAccumulator(header, _round_down(np.asarray(header.mins, dtype=np.float64)), span_s, stride)
        for start, count in windows:
            if reader.points_read != start:
                _seek(reader, path, start)
            acc.add(start, _read_chunk(reader, path, count))
    return acc.result(path, exact, n)


def _seek(reader: laspy.LasReader, path: Path, start: int) -> None:
    try:
        reader.seek(start)
    except _READ_ERRORS as exc:
        raise InputFormatError(
            f"{path} is truncated or corrupt: seeking to point {start:,} of {reader.header.point_count:,} failed "
            f"({_reason(exc)}); copy or export the file again"
        ) from None


class _ScanAccumulator:
    """Running totals of :func:`scan_points` over the blocks it reads."""

    def __init__(self, header: laspy.LasHeader, origin_m: NDArray[np.float64], span_s, stride: int) -> None:
        self.header, self.origin_m, self.span_s, self.stride = header, origin_m, span_s, stride
        self.t_min, self.t_max = np.inf, -np.inf
        self.n_read = self.n_nonfinite = 0
        self.first_nonfinite = -1
        self.n_outside = 0
        self.lo = np.full(3, np.inf)
        self.hi = np.full(3, -np.inf)
        self.samples: list[tuple[Points3, Times]] = []

    def add(self, start: int, points: laspy.ScaleAwarePointRecord) -> None:
        n = len(points)
        if n == 0:
            return
        t = np.asarray(points.array["gps_time"], dtype=np.float64)
        finite = np.isfinite(t)
        if not finite.all():
            if self.first_nonfinite < 0:
                self.first_nonfinite = start + int(np.argmin(finite))
            self.n_nonfinite += int(n - np.count_nonzero(finite))
        tf = t[finite]
        if tf.size:
            self.t_min, self.t_max = min(self.t_min, float(tf.min())), max(self.t_max, float(tf.max()))
            if self.span_s is not None:
                self.n_outside += count_outside(tf, self.span_s)
        scales = np.asarray(self.header.scales, dtype=np.float64)
        offsets = np.asarray(self.header.offsets, dtype=np.float64)
        for i, name in enumerate("XYZ"):
            ints = points.array[name]
            ends = np.array([ints.min(), ints.max()], dtype=np.float64) * scales[i] + offsets[i]
            self.lo[i], self.hi[i] = min(self.lo[i], ends.min()), max(self.hi[i], ends.max())
        keep = np.arange((-self.n_read) % self.stride, n, self.stride)  # every stride-th point read
        self.n_read += n
        if keep.size:
            shift = offsets - self.origin_m
            xyz = np.column_stack([points.array[name][keep] * scales[i] + shift[i] for i, name in enumerate("XYZ")])
            self.samples.append((xyz, t[keep]))

    def result(self, path: Path, exact: bool, point_count: int) -> PointScan:
        xyz = np.concatenate([s[0] for s in self.samples]) if self.samples else np.empty((0, 3))
        t = np.concatenate([s[1] for s in self.samples]) if self.samples else np.empty(0)
        span = (self.t_min, self.t_max) if np.isfinite(self.t_min) else None
        return PointScan(path, exact, point_count, self.n_read, span, self.n_nonfinite, self.first_nonfinite,
                         self.n_outside if self.span_s is not None else None, self.lo, self.hi, self.origin_m,
                         xyz, t)
