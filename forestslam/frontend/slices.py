"""Height slices: the points of a band above the DTM, cut chunk by chunk as the cloud streams past
(:func:`extract_slice`), and the slice they make (:class:`SlicePoints`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np
from numpy.typing import NDArray

from .ground import GroundModel

__all__ = ["SlicePoints", "extract_slice"]

Points3 = NDArray[np.float64]  # (n, 3) metres
Times = NDArray[np.float64]  # (n,) seconds


@dataclass(frozen=True)
class SlicePoints:
    """Points of a horizontal band above ground, in local metres.

    Attributes
    ----------
    xyz_m : (n, 3) local coordinates.
    gps_time_s : (n,) point times, or None when the cloud has none.
    height_above_ground_m : (n,) height above the DTM.
    index : (n,) int64 index of each point in the source (file order, from the block's ``start``).
    """

    xyz_m: Points3
    gps_time_s: Times | None
    height_above_ground_m: NDArray[np.float64]
    index: NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.xyz_m.shape[0])

    @staticmethod
    def concatenate(parts: Iterable["SlicePoints"]) -> "SlicePoints":
        """One slice from the per-chunk slices (times kept only when every part has them)."""
        parts = list(parts)
        if not parts:
            return SlicePoints(np.empty((0, 3)), np.empty(0), np.empty(0), np.empty(0, np.int64))
        times = [p.gps_time_s for p in parts if p.gps_time_s is not None]
        return SlicePoints(
            np.concatenate([p.xyz_m for p in parts]),
            None if len(times) < len(parts) else np.concatenate(times),
            np.concatenate([p.height_above_ground_m for p in parts]),
            np.concatenate([p.index for p in parts]),
        )

    def subset(self, mask_or_index: NDArray) -> "SlicePoints":
        """The points selected by a boolean mask or an index array."""
        t = self.gps_time_s
        return SlicePoints(
            self.xyz_m[mask_or_index],
            None if t is None else t[mask_or_index],
            self.height_above_ground_m[mask_or_index],
            self.index[mask_or_index],
        )


def extract_slice(
    xyz_m: Points3,
    gps_time_s: Times | None,
    model: GroundModel,
    lo_m: float,
    hi_m: float,
    start: int = 0,
    height_above_ground_m: NDArray[np.float64] | None = None,
) -> SlicePoints:
    """Points of one chunk whose height above ground lies in [lo_m, hi_m).

    Parameters
    ----------
    xyz_m : (n, 3) local points of the chunk.
    gps_time_s : (n,) their times, or None.
    model : the DTM.
    lo_m, hi_m : band edges above ground, metres (e.g. 3.0–3.5 m for the correction, 1.0–1.6 m for DBH).
    start : index of the chunk's first point in the source (``PointBlock.start``).
    height_above_ground_m : the chunk's heights above ``model`` when already computed (saves the
        interpolation when several slices come from one chunk).

    Returns
    -------
    SlicePoints
    """
    if not lo_m < hi_m:
        raise ValueError(f"slice lower edge {lo_m} m must be below its upper edge {hi_m} m")
    hag = model.height_above_ground(xyz_m) if height_above_ground_m is None else height_above_ground_m
    keep = np.flatnonzero((hag >= lo_m) & (hag < hi_m))
    return SlicePoints(
        np.asarray(xyz_m, dtype=np.float64)[keep],
        None if gps_time_s is None else np.asarray(gps_time_s, dtype=np.float64)[keep],
        hag[keep],
        keep.astype(np.int64) + int(start),
    )
