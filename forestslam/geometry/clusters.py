"""Grouping points: in x, y by density (:func:`cluster_xy`, DBSCAN on occupied cells) or by single
linkage (:func:`connected_parts`), and in time, into runs between pauses (:func:`split_by_time_gaps`):
the passes of a scanner over a stem."""

from __future__ import annotations

import numba as nb
import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

__all__ = ["cluster_xy", "connected_parts", "split_by_time_gaps"]

Points2 = NDArray[np.float64]  # (n, 2) metres

_CLUSTER_CELL_M = 0.02  # DBSCAN runs on occupied cells of this size (weighted by their point counts)


def cluster_xy(xy_m: Points2, eps_m: float, min_samples: int) -> NDArray[np.int64]:
    """(n,) DBSCAN labels of points in x, y (−1: noise), computed on occupied 2 cm cells.

    Each cell counts with its number of points, so ``min_samples`` still counts points; merging points
    2 cm apart changes neighbourhoods by at most a cell diagonal (2.8 cm), small against ``eps_m``.
    Cells are neighbours when their centres lie within ``eps_m``; labels are numbered in the order of
    each cluster's first core cell (cells sorted by x, then y), as scikit-learn's DBSCAN numbers them.

    >>> cluster_xy(np.array([[0.0, 0.0], [0.05, 0.0], [0.1, 0.0], [5.0, 5.0]]), 0.1, 2).tolist()
    [0, 0, 0, -1]
    """
    xy = np.asarray(xy_m, dtype=np.float64)
    if len(xy) == 0:
        return np.empty(0, dtype=np.int64)
    cell = min(_CLUSTER_CELL_M, eps_m / 3)
    keys = np.floor((xy - xy.min(axis=0)) / cell).astype(np.int64)
    ny = int(keys[:, 1].max()) + 1
    cells, inverse, counts = np.unique(keys[:, 0] * ny + keys[:, 1], return_inverse=True, return_counts=True)
    labels = _grid_dbscan(cells // ny, cells % ny, counts.astype(np.float64), eps_m / cell, float(min_samples))
    return labels[inverse.ravel()]


# DBSCAN on the occupied cells in numba: the cells lie on a grid, so a cell's neighbours are found by
# integer offsets within the sorted cells; scikit-learn's ball queries and per-cell neighbour lists
# were 60 % of the clustering time.
@nb.njit(cache=True, nogil=True)
def _cell_neighbours(i, ix, iy, row_start, reach, out):  # pragma: no cover - numba
    """Fill ``out`` with the cells whose (ix, iy) lie within ``reach`` cells of cell i; return their count."""
    n_rows = row_start.shape[0] - 1
    r = int(np.floor(reach))
    k = 0
    for di in range(-r, r + 1):
        x = ix[i] + di
        lo_row, hi_row = 0, n_rows  # the row holding x, by bisection over the rows' first cells
        while lo_row < hi_row:
            mid = (lo_row + hi_row) // 2
            if ix[row_start[mid]] < x:
                lo_row = mid + 1
            else:
                hi_row = mid
        if lo_row == n_rows or ix[row_start[lo_row]] != x:
            continue
        half = int(np.floor(np.sqrt(max(reach * reach - di * di, 0.0))))
        y0 = iy[i] - half
        lo, hi = row_start[lo_row], row_start[lo_row + 1]
        while lo < hi:  # first cell of the row at y >= y0
            mid = (lo + hi) // 2
            if iy[mid] < y0:
                lo = mid + 1
            else:
                hi = mid
        end = row_start[lo_row + 1]
        while lo < end and iy[lo] <= iy[i] + half:
            out[k] = lo
            k += 1
            lo += 1
    return k


@nb.njit(cache=True, nogil=True)
def _grid_dbscan(ix, iy, weight, reach, min_weight):  # pragma: no cover - numba
    """DBSCAN labels of grid cells sorted by (ix, iy), weighted, neighbours within ``reach`` cells."""
    n = ix.shape[0]
    reach = reach * (1.0 + 1e-9)  # offsets exactly at eps count (DBSCAN: distance <= eps), whatever the rounding
    starts = [0]
    for i in range(1, n):
        if ix[i] != ix[i - 1]:
            starts.append(i)
    starts.append(n)
    row_start = np.array(starts)
    r = int(np.floor(reach))
    buf = np.empty((2 * r + 1) ** 2, dtype=np.int64)
    core = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        k = _cell_neighbours(i, ix, iy, row_start, reach, buf)
        total = 0.0
        for m in range(k):
            total += weight[buf[m]]
        core[i] = total >= min_weight
    labels = np.full(n, -1, dtype=np.int64)
    stack = np.empty(n, dtype=np.int64)
    label = 0
    for i in range(n):
        if labels[i] != -1 or not core[i]:
            continue
        labels[i] = label
        stack[0] = i
        top = 1
        while top > 0:  # grow the cluster from its core cells; border cells join the first cluster reaching them
            top -= 1
            j = stack[top]
            if not core[j]:
                continue
            k = _cell_neighbours(j, ix, iy, row_start, reach, buf)
            for m in range(k):
                v = buf[m]
                if labels[v] == -1:
                    labels[v] = label
                    stack[top] = v
                    top += 1
        label += 1
    return labels


def connected_parts(xy: NDArray[np.float64], eps_m: float) -> list[NDArray[np.int64]]:
    """Index sets of the points linked by chains of neighbours closer than ``eps_m`` (single linkage),
    in the order of their first point."""
    if len(xy) == 0:
        return []
    pairs = cKDTree(xy).query_pairs(eps_m, output_type="ndarray")
    label = _component_labels(len(xy), pairs.astype(np.int64).reshape(-1, 2))
    if label.max(initial=0) == 0:
        return [np.arange(len(xy))]
    order = np.argsort(label, kind="stable")
    return np.split(order, np.flatnonzero(np.diff(label[order])) + 1)


# Union-find in numba: building a sparse graph for scipy's connected_components cost more than the
# neighbour search, for thousands of small passes.
@nb.njit(cache=True, nogil=True)
def _component_labels(n, pairs):  # pragma: no cover - numba
    """(n,) component of every node of the graph with edges ``pairs`` (m, 2), numbered by first node."""
    parent = np.arange(n)
    for e in range(pairs.shape[0]):
        a, b = pairs[e, 0], pairs[e, 1]
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        while parent[b] != b:
            parent[b] = parent[parent[b]]
            b = parent[b]
        if a != b:
            parent[max(a, b)] = min(a, b)
    label = np.full(n, -1)
    count = 0
    for i in range(n):
        r = i
        while parent[r] != r:
            r = parent[r]
        if label[r] < 0:
            label[r] = count
            count += 1
        label[i] = label[r]
    return label


def split_by_time_gaps(gps_time_s: NDArray[np.float64], gap_s: float, stable: bool = True) -> list[NDArray[np.int64]]:
    """Indices of runs of points, in time order, separated by pauses longer than ``gap_s``.

    ``stable`` keeps points of equal time in their given order; False sorts as numpy does by default
    (quicksort), which may reorder them. A run's point order feeds the RANSAC draws of a circle fitted
    to it, so each caller keeps the order its fits were tuned on.

    >>> [r.tolist() for r in split_by_time_gaps(np.array([0.0, 0.1, 5.0, 0.2, 5.1]), 1.0)]
    [[0, 1, 3], [2, 4]]
    """
    t = np.asarray(gps_time_s, dtype=np.float64)
    order = np.argsort(t, kind="stable" if stable else "quicksort")
    cut = np.flatnonzero(np.diff(t[order]) > gap_s) + 1
    return np.split(order, cut)
