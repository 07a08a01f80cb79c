"""Detected stems matched one-to-one to reference stems within a gate (Hungarian assignment)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .values import F64, I64, Points2


@dataclass(frozen=True)
class StemMatch:
    """One-to-one pairs of detected and reference stems.

    Attributes
    ----------
    detected : (m,) rows of the detected stems, ascending.
    reference : (m,) rows of their reference stems.
    distance_m : (m,) horizontal distance of each pair, metres, all below the gate.
    """

    detected: I64
    reference: I64
    distance_m: F64

    def __len__(self) -> int:
        return int(self.detected.shape[0])

    def reference_of_detected(self, n_detected: int) -> I64:
        """(n_detected,) the matched reference row of each detected stem, −1 when unmatched."""
        out = np.full(n_detected, -1, np.int64)
        out[self.detected] = self.reference
        return out


def match_stems(detected_xy_m: Points2, reference_xy_m: Points2, gate_m: float = 0.5) -> StemMatch:
    """Match detected stems to reference stems one-to-one within ``gate_m``.

    Among the matchings with the most pairs inside the gate, the one with the least summed distance
    (Hungarian assignment, ``scipy.optimize.linear_sum_assignment``), solved per group of stems that
    gate one another, so thousands of stems need no dense distance matrix.

    Parameters
    ----------
    detected_xy_m : (n, 2) detected stem centres, metres.
    reference_xy_m : (k, 2) reference stem centres, same frame.
    gate_m : largest distance of a pair, metres (pairs at exactly the gate are refused).

    Returns
    -------
    StemMatch

    >>> m = match_stems(np.array([[0.0, 0.0], [0.3, 0.0]]), np.array([[0.25, 0.0], [5.0, 5.0]]))
    >>> m.detected.tolist(), m.reference.tolist(), m.distance_m.round(2).tolist()
    ([1], [0], [0.05])
    """
    from scipy.optimize import linear_sum_assignment
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    det = np.asarray(detected_xy_m, dtype=np.float64).reshape(-1, 2)
    ref = np.asarray(reference_xy_m, dtype=np.float64).reshape(-1, 2)
    empty = StemMatch(np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0))
    if len(det) == 0 or len(ref) == 0:
        return empty
    pairs = cKDTree(det).sparse_distance_matrix(cKDTree(ref), gate_m, output_type="ndarray")
    pairs = pairs[pairs["v"] < gate_m]
    if len(pairs) == 0:
        return empty
    n = len(det)
    # Stems that can pair only within their group are matched group by group (exactly the same optimum).
    graph = coo_matrix((np.ones(len(pairs)), (pairs["i"], n + pairs["j"])), shape=(n + len(ref),) * 2)
    _, group = connected_components(graph, directed=False)
    out_d, out_r, out_dist = [], [], []
    pair_group = group[pairs["i"]]
    order = np.argsort(pair_group, kind="stable")
    for chunk in np.split(order, np.flatnonzero(np.diff(pair_group[order])) + 1):
        i, j, d = pairs["i"][chunk], pairs["j"][chunk], pairs["v"][chunk]
        rows, cols = np.unique(i), np.unique(j)
        # Out-of-gate pairs cost more than any matching's whole distance: the most pairs win first.
        refuse = gate_m * (min(len(rows), len(cols)) + 1)
        cost = np.full((len(rows), len(cols)), refuse)
        cost[np.searchsorted(rows, i), np.searchsorted(cols, j)] = d
        r, c = linear_sum_assignment(cost)
        ok = cost[r, c] < gate_m
        out_d.append(rows[r[ok]])
        out_r.append(cols[c[ok]])
        out_dist.append(cost[r[ok], c[ok]])
    d_rows, r_rows, dist = np.concatenate(out_d), np.concatenate(out_r), np.concatenate(out_dist)
    order = np.argsort(d_rows)
    return StemMatch(d_rows[order].astype(np.int64), r_rows[order].astype(np.int64), dist[order])
