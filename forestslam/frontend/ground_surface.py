"""The DTM's surface fits: the robust coarse-to-fine planes through the ground candidates (steps 2-4
of :mod:`.ground`), the per-node planes from the refinement's moments (step 5), and bilinear
interpolation between the nodes of a grid.

Every fit is a weighted least-squares plane per node, evaluated at the node, with a small ridge on
its slopes so that nearly collinear supports stay solvable. The candidate pyramid keeps the lowest
candidate of each 2 x 2 block (:func:`fit_ground_surface`); nodes without support take the coarser
level's surface, or, at the coarsest level and where the DTM's nodes still lack one, the nearest
supported node.
"""

from __future__ import annotations

import logging

import numba as nb
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from ..config import GroundConfig

__all__ = ["add_moments", "bilinear", "fit_ground_surface", "planes_from_moments"]

logger = logging.getLogger(__name__)

Grid = NDArray[np.float64]  # (ny, nx)

# A candidate this many tolerances *below* the local surface is a low outlier (multipath, noise):
# ground is rarely below the surface, so the band below is wider than the one above.
_BELOW_FACTOR = 3.0
# Planes are fitted this many times per level, each with the ground set of the previous fit.
_ITERATIONS = 3
# Fewest ground candidates a plane needs; fewer leave the node to the coarser level.
_MIN_SUPPORT = 4


def bilinear(grid: Grid, x0: float, y0: float, cell: float, x, y) -> NDArray[np.float64]:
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
        out[i, j] = bilinear(fallback, fb_x0, fb_y0, fb_cell, x0 + (j + 0.5) * cell, y0 + (i + 0.5) * cell)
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


def fit_ground_surface(
    cand: NDArray[np.float64], x0: float, y0: float, seed_cell: float, cfg: GroundConfig
) -> tuple[Grid, NDArray[np.bool_]]:
    """Steps 2-4: coarse-to-fine robust planes through the seed candidates (ny, nx, 3) of the grid at
    (x0, y0), then the DTM nodes of ``cfg.cell_m``: their heights (no NaN) and which were measured."""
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
            w = _ground_weights(cz - bilinear(surface, x0, y0, s_cell, cx, cy), has, tol)
        for _ in range(_ITERATIONS):
            heights, _support = _plane_heights(
                cx, cy, cz, w, x0, y0, cell, x0, y0, cell, cz.shape[0], cz.shape[1], half, _MIN_SUPPORT
            )
            heights = _fill_from(heights, surface, x0, y0, cell, x0, y0, s_cell)
            w = _ground_weights(cz - bilinear(heights, x0, y0, cell, cx, cy), has, tol)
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
    return heights, valid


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


# --- the refinement's planes -------------------------------------------------------------------


@nb.njit(cache=True, nogil=True)
def add_moments(xyz, hag, x0, y0, cell, band, sums):  # pragma: no cover - numba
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


def planes_from_moments(sums: NDArray[np.float64], cell: float, half_cells: int, min_points: int) -> Grid:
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
