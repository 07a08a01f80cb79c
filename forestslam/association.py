"""Which observations are the same tree: gated, one-to-one per pass, ambiguity kept out.

Observations are circles seen on one pass each. Two observations may be one tree when their centres
lie within the gate, their radii agree, and they were not seen at the same time (one pass cannot see a
tree twice). Pairs are merged closest first (single linkage under a compactness limit), which resolves
conflicts globally: an observation joins at most one tree, and a tree holds at most one observation
per pass. Where another tree's observation from the same pass sits almost as close as the chosen
partner, the observation is ambiguous — it is left out rather than guessed, so a dense stand cannot
pull two neighbours onto one circle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from .config import AssociationConfig

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

UNMATCHED, AMBIGUOUS = -1, -2


@dataclass(frozen=True)
class Association:
    """landmark : (m,) landmark index per observation; -1 no partner, -2 left out as ambiguous."""

    landmark: I64
    gate_m: float

    @property
    def n_landmarks(self) -> int:
        return int(self.landmark.max() + 1) if self.landmark.size and self.landmark.max() >= 0 else 0

    def counts(self) -> dict[str, int]:
        used = self.landmark >= 0
        return {"used": int(used.sum()), "unmatched": int(np.sum(self.landmark == UNMATCHED)),
                "ambiguous": int(np.sum(self.landmark == AMBIGUOUS)), "landmarks": self.n_landmarks}


class _Clusters:
    """Union-find over observations that tracks each cluster's members."""

    def __init__(self, n: int):
        self.parent = np.arange(n)
        self.members = {i: [i] for i in range(n)}

    def find(self, i: int) -> int:
        root = i
        while self.parent[root] != root:
            root = self.parent[root]
        while self.parent[i] != root:
            self.parent[i], i = root, self.parent[i]
        return root

    def union(self, a: int, b: int) -> None:
        if len(self.members[a]) < len(self.members[b]):
            a, b = b, a
        self.parent[b] = a
        self.members[a].extend(self.members.pop(b))


def _overlap_in_time(t0: F64, t1: F64, a: list[int], b: list[int]) -> bool:
    ta0, ta1 = t0[a][:, None], t1[a][:, None]
    tb0, tb1 = t0[b][None, :], t1[b][None, :]
    return bool(np.any((ta0 <= tb1) & (tb0 <= ta1)))


def associate(centre_xy_m: F64, radius_m: F64, t_start_s: F64, t_end_s: F64, gate_m: float,
              cfg: AssociationConfig) -> Association:
    """Group observations into trees.

    Parameters
    ----------
    centre_xy_m : (m, 2) observation circle centres in the current world frame.
    radius_m : (m,) their radii.
    t_start_s, t_end_s : (m,) time window of each observation (its pass).
    gate_m : largest centre distance of two observations of one tree (this round).
    """
    m = len(radius_m)
    if m == 0:
        return Association(np.empty(0, np.int64), gate_m)
    tree = cKDTree(centre_xy_m)
    pairs = tree.query_pairs(gate_m, output_type="ndarray")
    if len(pairs):
        d = np.hypot(*(centre_xy_m[pairs[:, 0]] - centre_xy_m[pairs[:, 1]]).T)
        r_a, r_b = radius_m[pairs[:, 0]], radius_m[pairs[:, 1]]
        tol = np.maximum(cfg.radius_tolerance_m, cfg.radius_tolerance_fraction * 0.5 * (r_a + r_b))
        same_pass = (t_start_s[pairs[:, 0]] <= t_end_s[pairs[:, 1]]) & (t_start_s[pairs[:, 1]] <= t_end_s[pairs[:, 0]])
        ok = (np.abs(r_a - r_b) <= tol) & ~same_pass
        pairs, d = pairs[ok], d[ok]
        order = np.argsort(d, kind="stable")
        pairs, d = pairs[order], d[order]
    clusters = _Clusters(m)
    for (a, b), dist in zip(pairs, d if len(pairs) else []):
        ra, rb = clusters.find(int(a)), clusters.find(int(b))
        if ra == rb:
            continue
        ma, mb = clusters.members[ra], clusters.members[rb]
        if _overlap_in_time(t_start_s, t_end_s, ma, mb):
            continue  # a tree holds one observation per pass
        merged = centre_xy_m[ma + mb]
        if np.max(np.hypot(*(merged - merged.mean(axis=0)).T)) > gate_m / 2:
            continue  # keep trees compact: single linkage must not chain neighbours together
        clusters.union(ra, rb)
    label = np.full(m, UNMATCHED, np.int64)
    roots = [r for r, mem in clusters.members.items() if len(mem) >= 2]
    root_label = {r: k for k, r in enumerate(roots)}
    for r in roots:
        label[clusters.members[r]] = root_label[r]
    label = _drop_ambiguous(centre_xy_m, t_start_s, t_end_s, label, tree, gate_m, cfg)
    return Association(_relabel(label), gate_m)


def _drop_ambiguous(centre_xy_m, t0, t1, label, tree, gate_m, cfg) -> I64:
    """Leave out observations whose partner is not clearly closer than another tree's observation."""
    decided = label          # judge every observation against the clustering as it was formed
    label = label.copy()
    for o in np.flatnonzero(decided >= 0):
        k = decided[o]
        mates = np.flatnonzero((decided == k) & (np.arange(len(decided)) != o))
        d_own = np.min(np.hypot(*(centre_xy_m[mates] - centre_xy_m[o]).T))
        near = tree.query_ball_point(centre_xy_m[o], gate_m)
        rivals = [j for j in near if decided[j] != k and j != o
                  and not (t0[j] <= t1[o] and t0[o] <= t1[j])]   # another pass, another tree
        if not rivals:
            continue
        d_rival = np.min(np.hypot(*(centre_xy_m[rivals] - centre_xy_m[o]).T))
        if d_rival < cfg.ambiguity_ratio * max(d_own, cfg.min_separation_m):
            label[o] = AMBIGUOUS
    # A tree left with a single observation constrains nothing.
    for k in np.unique(label[label >= 0]):
        members = np.flatnonzero(label == k)
        if len(members) < 2:
            label[members] = UNMATCHED
    return label


def _relabel(label: I64) -> I64:
    out = label.copy()
    keep = label >= 0
    _, out[keep] = np.unique(label[keep], return_inverse=True)
    return out
