"""LAS/LAZ files written: new ones from arrays, and copies with new coordinates.

Files are written in chunks with laspy's writer (never one huge write: laspy issue 352 reports corrupt
LAZ from ~60 M-point direct writes), through lazrs, in parallel where available. Every file written
goes through :func:`forestslam.io.atomic.atomic_output`.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import os
from pathlib import Path
from typing import BinaryIO, Callable, Iterator, Mapping

import laspy
import numba as nb
import numpy as np
from laspy.errors import LaspyException
from laspy.header import GpsTimeType
from laspy.vlrs.known import ExtraBytesVlr, WktCoordinateSystemVlr
from numpy.typing import NDArray

from ..errors import OutputError
from .atomic import atomic_output, write_failure_message
from .las_header import (
    _AXES,
    _INT32_MAX,
    _INT32_MIN,
    _ORIGIN_ROUNDING_M,
    GPS_TIME_TYPES,
    Points3,
    Times,
    _laz_backends,
    _LazrsError,
    _open_reader,
    _reason,
    _round_down,
)
from .las_read import (
    PointBlock,
    _block,
    _check_chunk_points,
    _check_fields,
    _iter_records,
    _resolve_origin,
    _xyz_fields,
)

__all__ = [
    "CoordinateRangeError",
    "rewrite_xyz",
    "write_points",
]

logger = logging.getLogger(__name__)

_GPS_TIME_TYPE_BY_NAME = {"adjusted_standard": GpsTimeType.STANDARD, "week_seconds": GpsTimeType.WEEK_TIME}
_SUFFIXES = (".las", ".laz")


class CoordinateRangeError(OutputError, ValueError):
    """Coordinates do not fit the LAS int32 range at the file's scale and offset."""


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
    version: str,
    point_format_id: int,
    scales,
    offsets,
    gps_time_type: str,
    crs_wkt: str | None,
    system_identifier: str,
    generating_software: str,
) -> laspy.LasHeader:
    try:
        header = laspy.LasHeader(version=version, point_format=int(point_format_id))
    except LaspyException as exc:
        raise ValueError(f"cannot combine LAS version {version} with point format {point_format_id}: {exc}") from None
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
            raise ValueError(
                f"cannot set field {name!r} for point format {header.point_format.id}; settable: {', '.join(settable)}"
            )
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
        writer = laspy.open(
            stream, mode="w", header=header, do_compress=compress, laz_backend=_laz_backends(), closefd=True
        )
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
    system_identifier: str = "forestslam",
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
    header = _new_header(
        version, point_format_id, scales, offsets, gps_time_type, crs_wkt, system_identifier, generating_software
    )
    _add_extra_dims(header, extra_fields or {}, point_format_id)
    gps_time_s, arrays = _check_write_arrays(header, xyz, gps_time_s, {**(fields or {}), **(extra_fields or {})})
    counts = _integers_from_shifted(xyz - header.offsets, header.scales, header.offsets, path, "")

    with atomic_output(path) as tmp, _open_writer(tmp, header, compress, path) as writer:
        for start in range(0, len(xyz), chunk_points):
            stop = min(start + chunk_points, len(xyz))
            _write_record(writer, _chunk_record(header, counts, gps_time_s, arrays, start, stop), path)
    logger.debug("wrote %d points to %s", len(xyz), path)


def _add_extra_dims(header: laspy.LasHeader, extra_fields: Mapping[str, np.ndarray], point_format_id: int) -> None:
    """Declare each extra field as an extra-bytes dimension of the array's dtype; none may shadow a standard one."""
    for name, values in extra_fields.items():
        if name in header.point_format.dimension_names:
            raise ValueError(f"extra field {name!r} clashes with a dimension of point format {point_format_id}")
        header.add_extra_dim(laspy.ExtraBytesParams(name=name, type=np.asarray(values).dtype))


def _chunk_record(
    header: laspy.LasHeader,
    counts: NDArray[np.int32],
    gps_time_s: Times | None,
    arrays: Mapping[str, np.ndarray],
    start: int,
    stop: int,
) -> laspy.ScaleAwarePointRecord:
    """Points ``start:stop`` as a record: the stored coordinates, the times, every other field."""
    points = laspy.ScaleAwarePointRecord.zeros(stop - start, header=header)
    for i, name in enumerate("XYZ"):
        points.array[name] = counts[start:stop, i]
    if gps_time_s is not None:
        points.array["gps_time"] = gps_time_s[start:stop]
    for name, values in arrays.items():
        points[name] = values[start:stop]
    return points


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
            raise OutputError(f"cannot rewrite {src}: waveform data stored inside the file is not supported")
        # Source extra-bytes VLR before the writer resets its statistics fields (restored at the end).
        extra_bytes_vlrs = copy.deepcopy(header.vlrs.get("ExtraBytesVlr"))
        scales = np.asarray(header.scales, dtype=np.float64)
        shift_m = origin - np.asarray(header.offsets, dtype=np.float64)  # local → relative to offset
        done = 0
        with atomic_output(dst, protect=(src,)) as tmp, _open_writer(tmp, header, compress, dst) as writer:
            for start, points in _iter_records(reader, src, chunk_points):
                block = _block(points, header, origin, fields, start, gps_time=True)
                _replace_xyz(points, new_xyz(block), block.xyz_m.shape, shift_m, scales, header.offsets, dst)
                _write_record(writer, points, dst)
                done += len(points)
                if progress is not None:
                    progress(done)
            _restore_extra_bytes_vlr(writer.header, extra_bytes_vlrs)
            if header.version.minor >= 4 and header.evlrs:
                writer.write_evlrs(header.evlrs)
    logger.debug("rewrote %d points of %s into %s", done, src, dst)
    return done


def _replace_xyz(points, new_xyz_m, block_shape: tuple, shift_m, scales, offsets, dst: Path) -> None:
    """Store a chunk's new local coordinates in its record, as counts of the scale from the offset."""
    xyz_new = np.asarray(new_xyz_m, dtype=np.float64)
    if xyz_new.shape != block_shape:
        raise ValueError(f"new_xyz returned shape {xyz_new.shape} for a block of shape {block_shape}")
    # Straight into the record; the numpy path only to name what does not fit (it raises).
    if not _store_counts(xyz_new, shift_m, scales, _xyz_fields(points)):
        counts = _integers_from_shifted(xyz_new + shift_m, scales, offsets, dst, "new ")
        for i, name in enumerate("XYZ"):
            points.array[name] = counts[:, i]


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
