"""LAS/LAZ points around a local origin, read in chunks.

Survey coordinates are large (x ≈ 385 000 m, y ≈ 6 790 000 m), so every coordinate read leaves here
relative to a local origin, ``xyz_local = xyz_world − origin_m``, computed in float64 straight from the
stored integers (``X · scale + (offset − origin)``) so no precision is lost on the way.

Files are read in chunks with laspy's reader, through lazrs, in parallel where available; of a LAZ 1.4
file only the layers holding the dimensions asked for are decompressed.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Collection, Iterable, Iterator

import laspy
import numba as nb
import numpy as np
from numpy.typing import NDArray

from ..errors import InputFormatError
from .las_header import _READ_ERRORS, Points3, Times, _open_reader, _reason, _round_down

__all__ = [
    "PointBlock",
    "iter_point_chunks",
    "pass_block_points",
    "read_points",
]

#: A streamed pass reads at least this many blocks, so its progress advances by 1/16 at most ...
PASS_BLOCKS = 16
#: ... unless the blocks would get smaller than one LAZ chunk (50 000 points by default).
MIN_BLOCK_POINTS = 50_000

_Layer = laspy.DecompressionSelection
#: The LAZ 1.4 layer (point formats 6–10) holding each standard dimension. Extra bytes share one layer.
_LAYER_OF_DIMENSION: dict[str, laspy.DecompressionSelection] = {
    **dict.fromkeys(("X", "Y", "return_number", "number_of_returns", "scanner_channel"), _Layer.XY_RETURNS_CHANNEL),
    "Z": _Layer.Z,
    "classification": _Layer.CLASSIFICATION,
    **dict.fromkeys(
        ("synthetic", "key_point", "withheld", "overlap", "scan_direction_flag", "edge_of_flight_line"), _Layer.FLAGS
    ),
    "intensity": _Layer.INTENSITY,
    "scan_angle": _Layer.SCAN_ANGLE,
    "user_data": _Layer.USER_DATA,
    "point_source_id": _Layer.POINT_SOURCE_ID,
    "gps_time": _Layer.GPS_TIME,
    **dict.fromkeys(("red", "green", "blue"), _Layer.RGB),
    "nir": _Layer.NIR,
    **dict.fromkeys(
        ("wavepacket_index", "wavepacket_offset", "wavepacket_size", "return_point_wave_location", "x_t", "y_t", "z_t"),
        _Layer.WAVEPACKET,
    ),
}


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


def _check_fields(path: Path, header: laspy.LasHeader, fields: tuple[str, ...]) -> tuple[str, ...]:
    fields = tuple(fields)
    available = tuple(header.point_format.dimension_names)
    unknown = [f for f in fields if f not in available]
    if unknown:
        raise InputFormatError(
            f"{path} has no dimension {', '.join(map(repr, unknown))}; available: {', '.join(available)}"
        )
    return fields


def _decompression_selection(names: Iterable[str], extra_names: Collection[str] = ()) -> laspy.DecompressionSelection:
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


def _selection_for(header: laspy.LasHeader, fields: tuple[str, ...], gps_time: bool) -> laspy.DecompressionSelection:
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


def _block(
    points: laspy.ScaleAwarePointRecord,
    header: laspy.LasHeader,
    origin_m: NDArray[np.float64],
    fields: tuple[str, ...],
    start: int,
    gps_time: bool,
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


def pass_block_points(total_points: int, chunk_points: int) -> int:
    """Points per block of a streamed pass over ``total_points``: at most ``chunk_points`` (memory), and
    at most 1/:data:`PASS_BLOCKS` of the pass, so its progress moves in small steps (not 0 → 100 % for a
    cloud of one chunk), but never fewer than :data:`MIN_BLOCK_POINTS` (per-block costs stay negligible).

    >>> pass_block_points(1_600_000, 2_000_000), pass_block_points(30_000_000, 2_000_000)
    (100000, 1875000)
    >>> pass_block_points(200_000, 2_000_000), pass_block_points(200_000, 20_000)
    (50000, 20000)
    """
    per_pass = -(-int(total_points) // PASS_BLOCKS)  # ceil
    return max(1, min(int(chunk_points), max(per_pass, MIN_BLOCK_POINTS)))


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


def _plan_read(
    path: Path, origin_m, fields: tuple[str, ...], gps_time: bool
) -> tuple[tuple[str, ...], NDArray[np.float64], laspy.DecompressionSelection]:
    """(fields, origin, selection) of a read, from the header; a bad file or field fails here."""
    with _open_reader(path) as reader:
        fields = _check_fields(path, reader.header, fields)
        return fields, _resolve_origin(reader.header, origin_m), _selection_for(reader.header, fields, gps_time)


def _iter_blocks(
    path: Path,
    chunk_points: int,
    origin_m,
    fields: tuple[str, ...],
    gps_time: bool,
    selection: laspy.DecompressionSelection,
) -> Iterator[PointBlock]:
    with _open_reader(path, selection) as reader:
        for start, points in _iter_records(reader, path, chunk_points):
            yield _block(points, reader.header, origin_m, fields, start, gps_time)


def read_points(
    path: str | os.PathLike, origin_m=None, fields: tuple[str, ...] = (), *, gps_time: bool = True
) -> PointBlock:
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
