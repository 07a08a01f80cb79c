"""Ground under the canopy: a DTM from streamed points, and height above ground.

Method (coarse-to-fine robust interpolation of ground candidates, after Kraus & Pfeifer 1998 and
Pfeifer et al. 2001, with candidates as in most MLS ground filters):

1. While streaming (:class:`DtmAccumulator`), keep the lowest point (its x, y and z, so slopes do not
   bias it) of every seed cell of half the DTM cell. Only these per-cell statistics stay in memory,
   never the points.
2. Build a pyramid: each coarser level keeps the lowest candidate of its 2 × 2 children, up to
   ``coarse_cell_m``, where almost every cell holds some ground return even under shrubs.
3. From the coarsest level down, fit a weighted local plane around every cell to the candidates
   within a window of ``window_cells`` cells; a candidate lying more than the level's tolerance above
   (or three times that below) the surface is not ground. Planes tilt with the terrain, so a slope
   does not look like an obstacle; only the terrain's curvature within the window has to fit into the
   tolerance, which is why the tolerance grows with the cell (×2 per level).
4. The DTM nodes (cell centres of ``cell_m``) get a final plane fit to the finest ground candidates;
   nodes without support take the coarser surface, then the nearest value (the ``valid`` mask says
   which nodes were measured). Steps 2–4: :func:`~forestslam.frontend.ground_surface.fit_ground_surface`.
5. A second streamed pass (:class:`DtmRefiner`) re-fits every node to *all* points within
   ``refine_band_m`` of that surface (planes from per-cell moments, :mod:`.ground_surface`): lowest
   points sit on noise minima and in relief troughs.

Measured on the simulated scenes against the exact terrain under canopy (bench/bench_frontend.py):
plain cell minima 57–71 cm RMSE (shrubs, stems), a grey opening of them 7–14 cm (biased low on slopes),
steps 1–4 3.0–4.6 cm, with step 5 1.3–2.2 cm.

Height slices above this DTM are cut chunk by chunk in :mod:`.slices`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numba as nb
import numpy as np
from numpy.typing import NDArray

from ..config import GroundConfig
from .ground_surface import add_moments, bilinear, fit_ground_surface, planes_from_moments

__all__ = ["DtmAccumulator", "DtmRefiner", "GroundModel"]

logger = logging.getLogger(__name__)

Points3 = NDArray[np.float64]  # (n, 3) metres
Grid = NDArray[np.float64]  # (ny, nx)

# Seed cells grow in steps of this many cells when a chunk falls outside the current grid.
_GROW_CELLS = 64


# --- the model ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class GroundModel:
    """A digital terrain model on a regular grid, with holes filled.

    Node ``(i, j)`` lies at the centre of its cell: ``x = x0_m + (j + 0.5)·cell_m``,
    ``y = y0_m + (i + 0.5)·cell_m``; heights between nodes are bilinear, and points beyond the outer
    nodes take the edge value.

    Attributes
    ----------
    x0_m, y0_m : lower-left corner of the grid, local metres.
    cell_m : node spacing, metres.
    heights_m : (ny, nx) terrain height at the nodes, local metres; no NaN.
    valid : (ny, nx) bool, True where the height rests on ground returns near the node, False where
        it was filled from coarser levels or the nearest measured node.
    """

    x0_m: float
    y0_m: float
    cell_m: float
    heights_m: Grid
    valid: NDArray[np.bool_]

    def __post_init__(self) -> None:
        h = np.array(self.heights_m, dtype=np.float64)
        v = np.array(self.valid, dtype=bool)
        if h.ndim != 2 or h.shape != v.shape or h.size == 0:
            raise ValueError(f"heights_m {h.shape} and valid {v.shape} must be one non-empty 2-D shape")
        if not np.all(np.isfinite(h)):
            raise ValueError("heights_m must be finite everywhere (fill holes before building the model)")
        h.setflags(write=False)
        v.setflags(write=False)
        object.__setattr__(self, "heights_m", h)
        object.__setattr__(self, "valid", v)

    @property
    def shape(self) -> tuple[int, int]:
        return self.heights_m.shape

    @property
    def coverage(self) -> float:
        """Fraction of nodes measured rather than filled."""
        return float(self.valid.mean())

    def node_xy_m(self) -> tuple[Grid, Grid]:
        """(ny, nx) x and y of every node, local metres."""
        ny, nx = self.shape
        return np.meshgrid(
            self.x0_m + (np.arange(nx) + 0.5) * self.cell_m, self.y0_m + (np.arange(ny) + 0.5) * self.cell_m
        )

    def height_at(self, x_m: NDArray[np.float64], y_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """Terrain height at local (x, y) metres, bilinear between nodes; arrays of one shape.

        >>> m = GroundModel(0.0, 0.0, 1.0, np.array([[0.0, 1.0], [2.0, 3.0]]), np.ones((2, 2), bool))
        >>> float(m.height_at(np.array(1.0), np.array(1.0)))
        1.5
        """
        return bilinear(self.heights_m, self.x0_m, self.y0_m, self.cell_m, x_m, y_m)

    def height_above_ground(self, xyz_m: Points3) -> NDArray[np.float64]:
        """(n,) height of (n, 3) local points above the terrain below them, metres."""
        xyz_m = np.asarray(xyz_m, dtype=np.float64)
        return xyz_m[:, 2] - self.height_at(xyz_m[:, 0], xyz_m[:, 1])

    def is_valid_at(self, x_m: NDArray[np.float64], y_m: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Whether the node nearest to each (x, y) was measured (False outside the grid)."""
        ny, nx = self.shape
        j = np.floor((np.asarray(x_m) - self.x0_m) / self.cell_m).astype(np.int64)
        i = np.floor((np.asarray(y_m) - self.y0_m) / self.cell_m).astype(np.int64)
        inside = (i >= 0) & (i < ny) & (j >= 0) & (j < nx)
        out = np.zeros(np.shape(j), dtype=bool)
        out[inside] = self.valid[i[inside], j[inside]]
        return out


# --- streaming statistics -----------------------------------------------------------------------


@nb.njit(cache=True, nogil=True)
def _cell_range(xyz, cell):  # pragma: no cover - numba
    """(i_min, i_max, j_min, j_max, n) of the global cells of the finite rows of (n, 3) points (n: their count)."""
    i_min = j_min = np.iinfo(np.int64).max
    i_max = j_max = np.iinfo(np.int64).min
    n = 0
    for k in range(xyz.shape[0]):
        if not (np.isfinite(xyz[k, 0]) and np.isfinite(xyz[k, 1]) and np.isfinite(xyz[k, 2])):
            continue
        j, i = int(np.floor(xyz[k, 0] / cell)), int(np.floor(xyz[k, 1] / cell))
        i_min, i_max, j_min, j_max = min(i_min, i), max(i_max, i), min(j_min, j), max(j_max, j)
        n += 1
    return i_min, i_max, j_min, j_max, n


@nb.njit(cache=True, nogil=True)
def _keep_lowest(xyz, cell, i0, j0, low_x, low_y, low_z, count):  # pragma: no cover - numba
    """Per seed cell: the lowest point so far (strictly lower wins, so the first of equals stays);
    non-finite rows are skipped."""
    for k in range(xyz.shape[0]):
        x, y, z = xyz[k, 0], xyz[k, 1], xyz[k, 2]
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
            continue
        i, j = int(np.floor(y / cell)) - i0, int(np.floor(x / cell)) - j0
        count[i, j] += 1
        if z < low_z[i, j]:
            low_z[i, j] = z
            low_x[i, j] = x
            low_y[i, j] = y


class DtmAccumulator:
    """Gather ground candidates chunk by chunk, then :meth:`finish` into a :class:`GroundModel`.

    Memory holds one candidate per seed cell (half the DTM cell), about 32 bytes a cell over the
    bounding box of the points seen (a 1 × 1 km area at 0.5 m DTM cells: 510 MB), never the points.
    The grid is anchored at multiples of the seed cell, so chunks may come in any size and the result
    equals that of one chunk holding every point.

    >>> acc = DtmAccumulator(GroundConfig())
    >>> acc.add(np.array([[0.1, 0.1, 5.0], [0.2, 0.1, 4.0]]))
    >>> acc.points_seen
    2
    """

    def __init__(self, cfg: GroundConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else GroundConfig()
        self.seed_cell_m = self.cfg.cell_m / 2.0
        self._i0 = self._j0 = 0  # global seed-cell index of the grid's first row / column
        self._low = np.empty((0, 0, 3))  # lowest (x, y, z) per seed cell, z = +inf when empty
        self._count = np.empty((0, 0), dtype=np.int64)
        self.points_seen = 0

    def add(self, xyz_m: Points3) -> None:
        """Fold an (n, 3) chunk of local points into the per-cell statistics (non-finite rows skipped)."""
        xyz_m = np.asarray(xyz_m, dtype=np.float64)
        if xyz_m.ndim != 2 or xyz_m.shape[1] != 3:
            raise ValueError(f"points must have shape (n, 3), got {xyz_m.shape}")
        xyz_m = np.ascontiguousarray(xyz_m)
        i_min, i_max, j_min, j_max, n = _cell_range(xyz_m, self.seed_cell_m)
        if n == 0:
            return
        self._ensure(i_min, i_max, j_min, j_max)
        low = self._low
        _keep_lowest(xyz_m, self.seed_cell_m, self._i0, self._j0, low[..., 0], low[..., 1], low[..., 2], self._count)
        self.points_seen += n

    def _ensure(self, i_min: int, i_max: int, j_min: int, j_max: int) -> None:
        """Grow the grid (in steps of whole blocks) until it holds the given global cell range."""
        ny, nx = self._count.shape
        if ny and i_min >= self._i0 and i_max < self._i0 + ny and j_min >= self._j0 and j_max < self._j0 + nx:
            return
        # Grow by whole blocks beyond what is needed, so a survey entering new ground grows rarely.
        pad = _GROW_CELLS
        if ny == 0:
            i0, i1, j0, j1 = i_min - pad, i_max + 1 + pad, j_min - pad, j_max + 1 + pad
        else:
            i0 = self._i0 if i_min >= self._i0 else i_min - pad
            j0 = self._j0 if j_min >= self._j0 else j_min - pad
            i1 = self._i0 + ny if i_max < self._i0 + ny else i_max + 1 + pad
            j1 = self._j0 + nx if j_max < self._j0 + nx else j_max + 1 + pad
        low = np.full((i1 - i0, j1 - j0, 3), np.inf)
        count = np.zeros((i1 - i0, j1 - j0), dtype=np.int64)
        if ny:
            si, sj = self._i0 - i0, self._j0 - j0
            low[si : si + ny, sj : sj + nx] = self._low
            count[si : si + ny, sj : sj + nx] = self._count
        self._low, self._count, self._i0, self._j0 = low, count, i0, j0

    def finish(self) -> GroundModel:
        """The DTM from everything added so far. Raises ValueError when no point was added."""
        if self.points_seen == 0:
            raise ValueError("no points were added: a DTM needs ground returns")
        # Crop to the occupied cells, padded to an even count so seed cells pair into DTM cells.
        rows = np.flatnonzero(self._count.any(axis=1))
        cols = np.flatnonzero(self._count.any(axis=0))
        gi0, gj0 = self._i0 + rows[0], self._j0 + cols[0]
        gi0 -= gi0 % 2
        gj0 -= gj0 % 2
        gi1, gj1 = self._i0 + rows[-1] + 1, self._j0 + cols[-1] + 1
        gi1 += (gi1 - gi0) % 2
        gj1 += (gj1 - gj0) % 2
        low = np.full((gi1 - gi0, gj1 - gj0, 3), np.inf)
        si, sj = gi0 - self._i0, gj0 - self._j0
        src = self._low[max(si, 0) : gi1 - self._i0, max(sj, 0) : gj1 - self._j0]
        low[max(-si, 0) : max(-si, 0) + src.shape[0], max(-sj, 0) : max(-sj, 0) + src.shape[1]] = src
        z = low[..., 2]
        empty = ~np.isfinite(z)
        cand = np.where(empty[..., None], np.nan, low)
        x0, y0 = gj0 * self.seed_cell_m, gi0 * self.seed_cell_m
        heights, valid = fit_ground_surface(cand, x0, y0, self.seed_cell_m, self.cfg)
        return GroundModel(float(x0), float(y0), float(self.cfg.cell_m), heights, valid)


class DtmRefiner:
    """Second streamed pass: re-fit every DTM node to *all* ground points near it, not only the lowest.

    The lowest point per cell sits on noise minima and in micro-relief troughs, so the first surface
    is 1–2 cm low and smooths the relief. This pass adds, per node cell, the moments of the points
    within ``refine_band_m`` of the first surface, then fits a plane per node: its own cell when that
    holds ``refine_min_points``, else its 3 × 3 neighbourhood, else the first surface stays.
    On the simulated scenes this took the DTM RMSE from 3.0–4.6 cm to 1.3–2.2 cm (see bench/).
    """

    _MOMENTS = ("1", "x", "y", "z", "xx", "xy", "yy", "xz", "yz")

    def __init__(self, model: GroundModel, cfg: GroundConfig | None = None) -> None:
        self.model = model
        self.cfg = cfg if cfg is not None else GroundConfig()
        self._sums = np.zeros((len(self._MOMENTS),) + model.shape)
        self.points_used = 0

    def add(self, xyz_m: Points3, height_above_ground_m: NDArray[np.float64] | None = None) -> None:
        """Fold an (n, 3) chunk of local points in: those within the band of the first surface count.

        ``height_above_ground_m`` may pass the chunk's heights above the first model, if already known.
        """
        m = self.model
        xyz_m = np.ascontiguousarray(xyz_m, dtype=np.float64)
        hag = m.height_above_ground(xyz_m) if height_above_ground_m is None else height_above_ground_m
        self.points_used += add_moments(
            xyz_m,
            np.ascontiguousarray(hag, dtype=np.float64),
            m.x0_m,
            m.y0_m,
            m.cell_m,
            self.cfg.refine_band_m,
            self._sums,
        )

    def finish(self) -> GroundModel:
        """The refined model (same grid as the first)."""
        m = self.model
        need = self.cfg.refine_min_points
        own = planes_from_moments(self._sums, m.cell_m, 0, need)
        wide = planes_from_moments(self._sums, m.cell_m, 1, need)
        heights = np.where(np.isfinite(own), own, np.where(np.isfinite(wide), wide, m.heights_m))
        valid = np.isfinite(wide) | m.valid
        logger.info(
            "DTM refined with %d ground points: %.1f %% of nodes from their own cell, %.1f %% from 3 x 3 cells",
            self.points_used,
            100 * np.isfinite(own).mean(),
            100 * (np.isfinite(wide) & ~np.isfinite(own)).mean(),
        )
        return GroundModel(m.x0_m, m.y0_m, m.cell_m, heights, valid)
