"""Ground under the canopy: a DTM from streamed points, height above ground, and height slices.

Method (coarse-to-fine robust interpolation of ground candidates, after Kraus & Pfeifer 1998 and
Pfeifer et al. 2001, with candidates as in most MLS ground filters):

1. While streaming, keep the lowest point (its x, y and z, so slopes do not bias it) of every seed cell
   of half the DTM cell. Only these per-cell statistics stay in memory, never the points.
2. Build a pyramid: each coarser level keeps the lowest candidate of its 2 × 2 children, up to
   ``coarse_cell_m``, where almost every cell holds some ground return even under shrubs.
3. From the coarsest level down, fit a weighted local plane around every cell to the candidates
   within a window of ``window_cells`` cells; a candidate lying more than the level's tolerance above
   (or three times that below) the surface is not ground. Planes tilt with the terrain, so a slope
   does not look like an obstacle; only the terrain's curvature within the window has to fit into the
   tolerance, which is why the tolerance grows with the cell (×2 per level).
4. The DTM nodes (cell centres of ``cell_m``) get a final plane fit to the finest ground candidates;
   nodes without support take the coarser surface, then the nearest value (the ``valid`` mask says
   which nodes were measured).
5. A second streamed pass (:class:`DtmRefiner`) re-fits every node to *all* points within
   ``refine_band_m`` of that surface: lowest points sit on noise minima and in relief troughs.

Measured on the simulated scenes against the exact terrain under canopy (bench/bench_frontend.py):
plain cell minima 57–71 cm RMSE (shrubs, stems), a grey opening of them 7–14 cm (biased low on slopes),
steps 1–4 3.0–4.6 cm, with step 5 1.3–2.2 cm.

Height slices (:func:`extract_slice`) select points by height above this DTM, chunk by chunk.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Iterable

import numba as nb
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from ..config import GroundConfig

__all__ = [
    "DtmAccumulator",
    "DtmRefiner",
    "GroundModel",
    "SlicePoints",
    "extract_slice",
]

logger = logging.getLogger(__name__)

Points3 = NDArray[np.float64]  # (n, 3) metres
Times = NDArray[np.float64]  # (n,) seconds
Grid = NDArray[np.float64]  # (ny, nx)

# A candidate this many tolerances *below* the local surface is a low outlier (multipath, noise):
# ground is rarely below the surface, so the band below is wider than the one above.
_BELOW_FACTOR = 3.0
# Planes are fitted this many times per level, each with the ground set of the previous fit.
_ITERATIONS = 3
# Fewest ground candidates a plane needs; fewer leave the node to the coarser level.
_MIN_SUPPORT = 4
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
        return _bilinear(self.heights_m, self.x0_m, self.y0_m, self.cell_m, x_m, y_m)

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


def _bilinear(grid: Grid, x0: float, y0: float, cell: float, x, y) -> NDArray[np.float64]:
    """Bilinear interpolation between cell-centre nodes, clamped to the edge nodes (NaN where x or y is)."""
    x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
    out = np.empty(x.shape)
    _bilinear_kernel(
        np.ascontiguousarray(grid, dtype=np.float64),
        float(x0),
        float(y0),
        float(cell),
        x.ravel(),
        y.ravel(),
        out.reshape(-1),
    )
    return out


# In numba: the front-end interpolates every point of the cloud once, and numpy's dozen temporaries
# per call cost more than the arithmetic.
@nb.njit(cache=True, nogil=True)
def _bilinear_kernel(grid, x0, y0, cell, x, y, out):  # pragma: no cover - numba
    ny, nx = grid.shape
    for k in range(x.shape[0]):
        if not (np.isfinite(x[k]) and np.isfinite(y[k])):
            out[k] = np.nan
            continue
        fx = min(max((x[k] - x0) / cell - 0.5, 0.0), max(nx - 1, 0))
        fy = min(max((y[k] - y0) / cell - 0.5, 0.0), max(ny - 1, 0))
        j = min(int(fx), max(nx - 2, 0))
        i = min(int(fy), max(ny - 2, 0))
        wx, wy = fx - j, fy - i
        j1, i1 = min(j + 1, nx - 1), min(i + 1, ny - 1)
        out[k] = (grid[i, j] * (1 - wx) + grid[i, j1] * wx) * (1 - wy) + (
            grid[i1, j] * (1 - wx) + grid[i1, j1] * wx
        ) * wy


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
        return _fit_dtm(cand, gj0 * self.seed_cell_m, gi0 * self.seed_cell_m, self.seed_cell_m, self.cfg)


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
        self.points_used += _add_moments(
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
        own = _planes_from_moments(self._sums, m.cell_m, 0, need)
        wide = _planes_from_moments(self._sums, m.cell_m, 1, need)
        heights = np.where(np.isfinite(own), own, np.where(np.isfinite(wide), wide, m.heights_m))
        valid = np.isfinite(wide) | m.valid
        logger.info(
            "DTM refined with %d ground points: %.1f %% of nodes from their own cell, %.1f %% from 3 x 3 cells",
            self.points_used,
            100 * np.isfinite(own).mean(),
            100 * (np.isfinite(wide) & ~np.isfinite(own)).mean(),
        )
        return GroundModel(m.x0_m, m.y0_m, m.cell_m, heights, valid)


@nb.njit(cache=True, nogil=True)
def _add_moments(xyz, hag, x0, y0, cell, band, sums):  # pragma: no cover - numba
    """Add the moments 1, x, y, z, xx, xy, yy, xz, yz (x, y relative to the node) of the points within
    ``band`` of the surface to ``sums`` (9, ny, nx) of their node cells; return how many counted."""
    ny, nx = sums.shape[1], sums.shape[2]
    used = 0
    for k in range(xyz.shape[0]):
        jf = np.floor((xyz[k, 0] - x0) / cell)
        i_f = np.floor((xyz[k, 1] - y0) / cell)
        if not (i_f >= 0 and i_f < ny and jf >= 0 and jf < nx and abs(hag[k]) <= band):  # NaN: not kept
            continue
        i, j = int(i_f), int(jf)
        # Coordinates relative to the node keep the sums well conditioned far from the origin.
        dx = xyz[k, 0] - (x0 + (j + 0.5) * cell)
        dy = xyz[k, 1] - (y0 + (i + 0.5) * cell)
        z = xyz[k, 2]
        sums[0, i, j] += 1.0
        sums[1, i, j] += dx
        sums[2, i, j] += dy
        sums[3, i, j] += z
        sums[4, i, j] += dx * dx
        sums[5, i, j] += dx * dy
        sums[6, i, j] += dy * dy
        sums[7, i, j] += dx * z
        sums[8, i, j] += dy * z
        used += 1
    return used


def _planes_from_moments(sums: NDArray[np.float64], cell: float, half_cells: int, min_points: int) -> Grid:
    """Plane heights at the nodes from per-cell moments pooled over ±half_cells (NaN: too few points)."""
    s1, sx, sy, sz, sxx, sxy, syy, sxz, syz = sums
    ny, nx = s1.shape
    acc = np.zeros_like(sums)
    for di in range(-half_cells, half_cells + 1):
        for dj in range(-half_cells, half_cells + 1):
            src = (slice(max(di, 0), ny + min(di, 0)), slice(max(dj, 0), nx + min(dj, 0)))
            dst = (slice(max(-di, 0), ny + min(-di, 0)), slice(max(-dj, 0), nx + min(-dj, 0)))
            ox, oy = dj * cell, di * cell  # the source cell's centre relative to the node
            a1, ax, ay, az = s1[src], sx[src], sy[src], sz[src]
            acc[0][dst] += a1
            acc[1][dst] += ax + ox * a1
            acc[2][dst] += ay + oy * a1
            acc[3][dst] += az
            acc[4][dst] += sxx[src] + 2 * ox * ax + ox * ox * a1
            acc[5][dst] += sxy[src] + ox * ay + oy * ax + ox * oy * a1
            acc[6][dst] += syy[src] + 2 * oy * ay + oy * oy * a1
            acc[7][dst] += sxz[src] + ox * az
            acc[8][dst] += syz[src] + oy * az
    n = acc[0]
    ok = n >= max(min_points, 3)
    n = np.where(ok, n, 1.0)
    mx, my, mz = acc[1] / n, acc[2] / n, acc[3] / n
    ridge = (0.05 * cell * (half_cells + 0.5)) ** 2  # as in _plane_heights: keeps thin supports solvable
    cxx = acc[4] / n - mx * mx + ridge
    cxy = acc[5] / n - mx * my
    cyy = acc[6] / n - my * my + ridge
    cxz = acc[7] / n - mx * mz
    cyz = acc[8] / n - my * mz
    det = cxx * cyy - cxy * cxy
    b = (cyy * cxz - cxy * cyz) / det
    c = (cxx * cyz - cxy * cxz) / det
    return np.where(ok, mz - b * mx - c * my, np.nan)


# --- the robust surface -------------------------------------------------------------------------


@nb.njit(cache=True)
def _plane_heights(
    cx, cy, cz, cw, cand_x0, cand_y0, cand_cell, node_x0, node_y0, node_cell, ny_n, nx_n, half_m, min_support
):  # pragma: no cover - numba
    """Weighted least-squares plane through the candidates within ±half_m of each node, at the node.

    Candidates are one per cell of their own grid (NaN where empty); weights 0 drop a candidate.
    Returns (ny_n, nx_n) heights (NaN without ``min_support`` candidates) and the support counts.
    """
    ny_c, nx_c = cz.shape
    out = np.full((ny_n, nx_n), np.nan)
    support = np.zeros((ny_n, nx_n), dtype=np.int64)
    # A small ridge on the slopes keeps nearly collinear supports solvable (slope → 0 across the line).
    ridge = (0.05 * half_m) ** 2
    for ni in range(ny_n):
        yc = node_y0 + (ni + 0.5) * node_cell
        i_lo = max(int(np.floor((yc - half_m - cand_y0) / cand_cell)), 0)
        i_hi = min(int(np.floor((yc + half_m - cand_y0) / cand_cell)), ny_c - 1)
        for nj in range(nx_n):
            xc = node_x0 + (nj + 0.5) * node_cell
            j_lo = max(int(np.floor((xc - half_m - cand_x0) / cand_cell)), 0)
            j_hi = min(int(np.floor((xc + half_m - cand_x0) / cand_cell)), nx_c - 1)
            s0 = sx = sy = sz = sxx = sxy = syy = sxz = syz = 0.0
            n = 0
            for i in range(i_lo, i_hi + 1):
                for j in range(j_lo, j_hi + 1):
                    w = cw[i, j]
                    if w <= 0.0:
                        continue
                    dx = cx[i, j] - xc
                    dy = cy[i, j] - yc
                    if abs(dx) > half_m or abs(dy) > half_m:
                        continue
                    z = cz[i, j]
                    n += 1
                    s0 += w
                    sx += w * dx
                    sy += w * dy
                    sz += w * z
                    sxx += w * dx * dx
                    sxy += w * dx * dy
                    syy += w * dy * dy
                    sxz += w * dx * z
                    syz += w * dy * z
            support[ni, nj] = n
            if n < min_support:
                continue
            mx, my, mz = sx / s0, sy / s0, sz / s0
            cxx = sxx / s0 - mx * mx + ridge
            cyy = syy / s0 - my * my + ridge
            cxy = sxy / s0 - mx * my
            cxz = sxz / s0 - mx * mz
            cyz = syz / s0 - my * mz
            det = cxx * cyy - cxy * cxy
            b = (cyy * cxz - cxy * cyz) / det
            c = (cxx * cyz - cxy * cxz) / det
            out[ni, nj] = mz - b * mx - c * my
    return out, support


def _fill_from(
    grid: Grid, fallback: Grid | None, x0: float, y0: float, cell: float, fb_x0: float, fb_y0: float, fb_cell: float
) -> Grid:
    """NaN nodes take the coarser surface (bilinear), or, without one, the nearest finite node."""
    holes = ~np.isfinite(grid)
    if not holes.any():
        return grid
    out = grid.copy()
    if fallback is not None:
        i, j = np.nonzero(holes)
        out[i, j] = _bilinear(fallback, fb_x0, fb_y0, fb_cell, x0 + (j + 0.5) * cell, y0 + (i + 0.5) * cell)
        return out
    if not np.isfinite(grid).any():
        raise ValueError("no ground surface could be fitted: too few points")
    _, (ii, jj) = ndimage.distance_transform_edt(holes, return_indices=True)
    return out[ii, jj]


def _coarsen(cand: NDArray[np.float64]) -> NDArray[np.float64]:
    """(ny, nx, 3) candidates → (ceil(ny/2), ceil(nx/2), 3): the lowest of each 2 × 2 block."""
    ny, nx, _ = cand.shape
    pad = np.full((ny + ny % 2, nx + nx % 2, 3), np.nan)
    pad[:ny, :nx] = cand
    blocks = pad.reshape(pad.shape[0] // 2, 2, pad.shape[1] // 2, 2, 3).transpose(0, 2, 1, 3, 4)
    blocks = blocks.reshape(blocks.shape[0], blocks.shape[1], 4, 3)
    z = np.where(np.isfinite(blocks[..., 2]), blocks[..., 2], np.inf)
    k = np.argmin(z, axis=2)
    out = np.take_along_axis(blocks, k[..., None, None], axis=2)[:, :, 0, :]
    out[~np.isfinite(np.min(z, axis=2))] = np.nan
    return out


def _fit_dtm(cand: NDArray[np.float64], x0: float, y0: float, seed_cell: float, cfg: GroundConfig) -> GroundModel:
    """Coarse-to-fine robust planes through the seed candidates (ny, nx, 3), then the DTM nodes."""
    levels = [cand]
    while seed_cell * 2 ** len(levels) <= cfg.coarse_cell_m + 1e-9 and min(levels[-1].shape[:2]) > 1:
        levels.append(_coarsen(levels[-1]))
    surface, s_cell = None, 0.0
    weights = None
    for level in range(len(levels) - 1, -1, -1):
        c = levels[level]
        cell = seed_cell * 2**level
        tol = cfg.tolerance_m * 2**level
        half = (cfg.window_cells + 0.5) * cell
        cx, cy, cz, has = _candidate_arrays(c, x0, y0, cell)
        if surface is None:
            w = has.astype(np.float64)
        else:
            w = _ground_weights(cz - _bilinear(surface, x0, y0, s_cell, cx, cy), has, tol)
        for _ in range(_ITERATIONS):
            heights, _support = _plane_heights(
                cx, cy, cz, w, x0, y0, cell, x0, y0, cell, cz.shape[0], cz.shape[1], half, _MIN_SUPPORT
            )
            heights = _fill_from(heights, surface, x0, y0, cell, x0, y0, s_cell)
            w = _ground_weights(cz - _bilinear(heights, x0, y0, cell, cx, cy), has, tol)
        logger.debug(
            "ground level %d (%.2f m cells): %d of %d candidates ground", level, cell, int(w.sum()), int(has.sum())
        )
        surface, s_cell, weights = heights, cell, w
    # The DTM nodes: planes through the finest ground candidates, centred on each node.
    cx, cy, cz, _ = _candidate_arrays(levels[0], x0, y0, seed_cell)
    ny, nx = (cz.shape[0] + 1) // 2, (cz.shape[1] + 1) // 2
    half = cfg.final_window_m / 2.0
    heights, support = _plane_heights(
        cx, cy, cz, weights, x0, y0, seed_cell, x0, y0, cfg.cell_m, ny, nx, half, _MIN_SUPPORT
    )
    valid = np.isfinite(heights)
    heights = _fill_from(heights, surface, x0, y0, cfg.cell_m, x0, y0, seed_cell)
    heights = _fill_from(heights, None, x0, y0, cfg.cell_m, 0, 0, 0)
    logger.info("DTM %d x %d nodes of %.2f m, %.1f %% measured", nx, ny, cfg.cell_m, 100 * valid.mean())
    return GroundModel(float(x0), float(y0), float(cfg.cell_m), heights, valid)


def _candidate_arrays(cand: NDArray[np.float64], x0: float, y0: float, cell: float):
    """x, y, z grids of candidates and their presence; empty cells get their centre (weight 0 anyway)."""
    has = np.isfinite(cand[..., 2])
    ny, nx = has.shape
    gx, gy = np.meshgrid(x0 + (np.arange(nx) + 0.5) * cell, y0 + (np.arange(ny) + 0.5) * cell)
    cx = np.where(has, cand[..., 0], gx)
    cy = np.where(has, cand[..., 1], gy)
    return cx, cy, np.ascontiguousarray(cand[..., 2]), has


def _ground_weights(residual_m: Grid, has: NDArray[np.bool_], tol_m: float) -> Grid:
    """1 for candidates within [−3·tol, tol] of the surface, else 0 (NaN residuals are no candidate)."""
    with np.errstate(invalid="ignore"):
        ok = has & (residual_m <= tol_m) & (residual_m >= -_BELOW_FACTOR * tol_m)
    return ok.astype(np.float64)


# --- height slices ------------------------------------------------------------------------------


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
