"""One look at a survey cloud's points before long work starts (used by :mod:`forestslam.validation`).

:func:`scan_points` reads gps_time and coordinates, whole for small clouds, in windows spread over the
file for large ones, and reports the time span, non-finite times, times outside a trajectory's span, the
points' bounds (:meth:`PointScan.stale_bounds` compares them with the header's) and an even sample.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import laspy
import numpy as np
from numpy.typing import NDArray

from ..errors import InputFormatError
from .las_header import (
    _AXES,
    _READ_ERRORS,
    LasInfo,
    Points3,
    Times,
    _header_info,
    _laz_backends,
    _open_reader,
    _reason,
    _round_down,
    read_las_info,
    require_gps_time,
)
from .las_read import _check_chunk_points, _decompression_selection, _read_chunk
from .timebase import count_outside

__all__ = [
    "FULL_SCAN_MAX_POINTS",
    "SCAN_WINDOWS",
    "SCAN_WINDOW_POINTS",
    "PointScan",
    "scan_points",
]

FULL_SCAN_MAX_POINTS = 5_000_000  # clouds up to this size are scanned whole (about 2 s), larger ones sampled
SCAN_WINDOWS = 64  # ... in this many windows spread over the file, the first and the last included
SCAN_WINDOW_POINTS = 8_192
_STALE_BOUNDS_TOLERANCE_M = 1.0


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
        return PointScan(
            path,
            exact,
            point_count,
            self.n_read,
            span,
            self.n_nonfinite,
            self.first_nonfinite,
            self.n_outside if self.span_s is not None else None,
            self.lo,
            self.hi,
            self.origin_m,
            xyz,
            t,
        )
