"""LAS/LAZ headers: what a file's header says, and the checks it must pass before its points are read.

Every file is opened through :func:`_open_reader`, which refuses, with one :class:`InputFormatError`
naming the file, what laspy would parse slowly or wrongly: VLR or EVLR counts that cannot fit, scales
that are zero or not finite, a LAS file shorter than its point count, a LAZ file cut before its chunk
table. :func:`read_las_info` gives the header as a :class:`LasInfo`, the GPS time type included;
:func:`check_survey_header` adds what a survey cloud needs (points, gps_time, storable bounds).
"""

from __future__ import annotations

import contextlib
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import laspy
import numpy as np
from laspy.errors import LaspyException
from laspy.header import GpsTimeType
from laspy.vlrs.known import LasZipVlr, WktCoordinateSystemVlr
from numpy.typing import NDArray

from ..errors import InputFormatError

__all__ = [
    "GPS_TIME_POINT_FORMATS",
    "GPS_TIME_TYPES",
    "LasInfo",
    "check_header_bounds",
    "check_survey_header",
    "read_las_info",
    "require_gps_time",
]

Points3 = NDArray[np.float64]  # (n, 3) metres
Times = NDArray[np.float64]  # (n,) seconds

GPS_TIME_TYPES = ("adjusted_standard", "week_seconds")
_INT32_MIN, _INT32_MAX = float(np.iinfo(np.int32).min), float(np.iinfo(np.int32).max)
_AXES = "xyz"
_LAYOUT_BYTES = 104  # LAS header up to and including the VLR count, all versions
_LAYOUT_BYTES_14 = 247  # LAS 1.4 header up to and including the EVLR count
_VLR_HEADER_BYTES = 54
_EVLR_HEADER_BYTES = 60
_ORIGIN_ROUNDING_M = 100.0
_CHUNKED_LAZ_COMPRESSORS = (2, 3)  # LASzip point-wise chunked (LAS ≤ 1.3) and layered chunked (1.4)

try:  # lazrs' own error class; the tuple below still catches it as RuntimeError without this import
    from lazrs import LazrsError as _LazrsError
except ImportError:  # pragma: no cover - lazrs is a dependency
    _LazrsError = RuntimeError

# What laspy/lazrs raise on malformed content. OSError covers unreadable files and short reads.
_READ_ERRORS = (
    LaspyException,
    _LazrsError,
    RuntimeError,
    ValueError,
    OSError,
    EOFError,
    IndexError,
    OverflowError,
    struct.error,
)


def _laz_backends() -> tuple[laspy.LazBackend, ...]:
    """lazrs, multi-threaded first; parallel and serial lazrs give byte-identical points."""
    wanted = (laspy.LazBackend.LazrsParallel, laspy.LazBackend.Lazrs)
    return tuple(b for b in wanted if b.is_available())


def _round_down(xyz_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Floor to a multiple of 100 m: a round origin or offset at the data minimum."""
    return np.floor(xyz_m / _ORIGIN_ROUNDING_M) * _ORIGIN_ROUNDING_M


# --- the header ---------------------------------------------------------------------------------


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


# --- opening a file -----------------------------------------------------------------------------


@contextlib.contextmanager
def _open_reader(
    path: Path,
    selection: laspy.DecompressionSelection | None = None,
    backends: tuple[laspy.LazBackend, ...] | None = None,
) -> Iterator[laspy.LasReader]:
    """Open ``path`` with laspy, turning every way it can fail into one InputFormatError.

    ``selection`` limits which LAZ 1.4 layers are decompressed (other files ignore it). A skipped
    layer's dimensions read as plausible garbage, each LAZ chunk's first value repeated, so only the
    dimensions it covers may be used (:func:`.las_read._decompression_selection`); ``backends`` replaces the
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
        raise InputFormatError(f"{path} has a corrupt header: a VLR or EVLR claims an impossible size") from None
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
        raise InputFormatError(f"{path} has a corrupt header: scales {scales.tolist()}, offsets {offsets.tolist()}")


def _reason(exc: BaseException) -> str:
    """The part of a library error worth showing, never empty."""
    return str(exc).strip() or type(exc).__name__


def _check_uncompressed_size(path: Path, header: laspy.LasHeader) -> None:
    """A LAS file must hold all the point records its header announces."""
    if header.are_points_compressed:
        _check_laz_chunk_table(path, header)
        return  # LAZ sizes are unknown before decompression; las_read._read_chunk catches short LAZ data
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


# --- checks of a survey cloud -------------------------------------------------------------------

#: Point formats that store gps_time, for messages.
GPS_TIME_POINT_FORMATS = (1, 3, 4, 5, 6, 7, 8, 9, 10)


def require_gps_time(info: LasInfo) -> None:
    """InputFormatError unless the cloud has points and a gps_time for each (the correction needs both)."""
    if info.point_count == 0:
        raise InputFormatError(
            f"{info.path} holds no points (its header counts 0); check that the export "
            f"finished, or choose the survey file that holds the scan"
        )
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
            raise InputFormatError(
                f"{where} are {lo}…{hi} m, which is not finite; repair the header (e.g. "
                f"recompute its bounds with lasinfo -repair_bb or PDAL) or export the cloud again"
            )
        if lo > hi:
            raise InputFormatError(
                f"{where} run from {lo:.3f} m down to {hi:.3f} m (minimum above maximum); "
                f"repair the header (e.g. lasinfo -repair_bb) or export the cloud again"
            )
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
