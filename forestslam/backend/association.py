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

from ..config import AssociationConfig, ControlConfig

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

UNMATCHED, AMBIGUOUS, INCONSISTENT = -1, -2, -3


@dataclass(frozen=True)
class Association:
    """landmark : (m,) landmark index per observation; -1 no partner, -2 left out as ambiguous, -3 left
    out because its offset from its partners disagrees with its neighbours' (a wrong tree)."""

    landmark: I64
    gate_m: float

    @property
    def n_landmarks(self) -> int:
        return int(self.landmark.max() + 1) if self.landmark.size and self.landmark.max() >= 0 else 0

    def counts(self) -> dict[str, int]:
        used = self.landmark >= 0
        return {
            "used": int(used.sum()),
            "unmatched": int(np.sum(self.landmark == UNMATCHED)),
            "ambiguous": int(np.sum(self.landmark == AMBIGUOUS)),
            "inconsistent": int(np.sum(self.landmark == INCONSISTENT)),
            "landmarks": self.n_landmarks,
        }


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


@dataclass(frozen=True)
class PassStacks:
    """The observations of one pass over one stem, band above band: the unit that is associated.

    stack : (m,) stack of every observation.
    lean_xy : (s, 2) each stack's lean (centre shift per metre of height) from its bands' centres;
        zero where its bands span less than a metre.
    ground_m : (s,) ground height under each stack (local metres); its centre is compared at
        ``ground_m + reference_height_m``, so passes that saw different bands of a leaning stem agree.
    radius_m, t_start_s, t_end_s : (s,) median radius and time window of its observations.
    """

    stack: I64
    lean_xy: F64
    ground_m: F64
    reference_height_m: float
    radius_m: F64
    t_start_s: F64
    t_end_s: F64

    def __len__(self) -> int:
        return int(self.lean_xy.shape[0])

    def centres(self, centre_xy_m: F64, z_m: F64) -> F64:
        """(s, 2) stack centres at the reference height, from the observations' current centres (m, 2)."""
        dz = self.ground_m[self.stack] + self.reference_height_m - z_m
        moved = centre_xy_m + dz[:, None] * self.lean_xy[self.stack]
        count = np.bincount(self.stack, minlength=len(self))
        return np.column_stack([np.bincount(self.stack, moved[:, k], len(self)) for k in (0, 1)]) / count[:, None]


def stack_passes(
    centre_xy_m: F64,
    z_m: F64,
    band: I64,
    band_middle_m: F64,
    radius_m: F64,
    t_start_s: F64,
    t_end_s: F64,
    cfg: AssociationConfig,
    same_pass_gap_s: float = 0.0,
) -> PassStacks:
    """Stack the observations of one pass over one stem across the bands of the column.

    Two observations of one pass (seen less than ``same_pass_gap_s`` apart: a tilted or multi-beam
    scanner sees a stem's bands at different moments), one or two bands apart, join when their centres lie
    within ``stack_gate_m`` plus what the largest lean (``stack_lean_max``) moves over their height
    difference, and their radii agree. A stem's passes are then compared centre to centre at one height
    (the column's middle), carried there along each stack's own lean.
    """
    m = len(radius_m)
    z_m, band = np.asarray(z_m, np.float64), np.asarray(band, np.int64)
    ground = z_m - np.asarray(band_middle_m, np.float64)[band]
    reference = float(np.mean([band_middle_m[0], band_middle_m[-1]])) if len(band_middle_m) else 0.0
    if m == 0:
        e = np.empty(0)
        return PassStacks(np.empty(0, np.int64), np.empty((0, 2)), e, reference, e, e, e)
    step = float(np.max(np.diff(band_middle_m))) if len(band_middle_m) > 1 else 0.0
    reach = cfg.stack_gate_m + cfg.stack_lean_max * 2 * step
    pairs = cKDTree(centre_xy_m).query_pairs(reach, output_type="ndarray") if step > 0 else np.empty((0, 2), int)
    clusters = _Clusters(m)
    if len(pairs):
        a, b = pairs[:, 0], pairs[:, 1]
        d = np.hypot(*(centre_xy_m[a] - centre_xy_m[b]).T)
        dz = np.abs(z_m[a] - z_m[b])
        tol = np.maximum(cfg.radius_tolerance_m, cfg.radius_tolerance_fraction * 0.5 * (radius_m[a] + radius_m[b]))
        ok = (
            (np.abs(band[a] - band[b]) <= 2)
            & (band[a] != band[b])
            & (t_start_s[a] <= t_end_s[b] + same_pass_gap_s)
            & (t_start_s[b] <= t_end_s[a] + same_pass_gap_s)
            & (d <= cfg.stack_gate_m + cfg.stack_lean_max * dz)
            & (np.abs(radius_m[a] - radius_m[b]) <= tol)
        )
        order = np.argsort(d[ok], kind="stable")
        for i, j in pairs[ok][order]:
            ri, rj = clusters.find(int(i)), clusters.find(int(j))
            if ri != rj:
                clusters.union(ri, rj)
    roots = np.array([clusters.find(i) for i in range(m)])
    _, stack = np.unique(roots, return_inverse=True)
    stack = stack.astype(np.int64)
    s = int(stack.max()) + 1
    lean = np.zeros((s, 2))
    ground_s = np.zeros(s)
    radius_s, t0, t1 = np.zeros(s), np.zeros(s), np.zeros(s)
    order = np.argsort(stack, kind="stable")
    for k, members in enumerate(np.split(order, np.flatnonzero(np.diff(stack[order])) + 1)):
        z = z_m[members]
        if z.max() - z.min() >= 1.0:
            slope = np.polyfit(z - z.mean(), centre_xy_m[members], 1)[0]
            norm = float(np.hypot(*slope))
            lean[k] = slope * min(1.0, cfg.stack_lean_max / max(norm, 1e-12))
        ground_s[k] = np.median(ground[members])
        radius_s[k] = np.median(radius_m[members])
        t0[k], t1[k] = t_start_s[members].min(), t_end_s[members].max()
    return PassStacks(stack, lean, ground_s, reference, radius_s, t0, t1)


def _overlap_in_time(t0: F64, t1: F64, a: list[int], b: list[int]) -> bool:
    ta0, ta1 = t0[a][:, None], t1[a][:, None]
    tb0, tb1 = t0[b][None, :], t1[b][None, :]
    return bool(np.any((ta0 <= tb1) & (tb0 <= ta1)))


def associate(
    centre_xy_m: F64, radius_m: F64, t_start_s: F64, t_end_s: F64, gate_m: float, cfg: AssociationConfig
) -> Association:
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
    label = _drop_inconsistent(centre_xy_m, 0.5 * (t_start_s + t_end_s), label, cfg)
    return Association(_relabel(label), gate_m)


def _drop_ambiguous(centre_xy_m, t0, t1, label, tree, gate_m, cfg) -> I64:
    """Leave out observations whose partner is not clearly closer than another tree's observation."""
    decided = label  # judge every observation against the clustering as it was formed
    label = label.copy()
    for o in np.flatnonzero(decided >= 0):
        k = decided[o]
        mates = np.flatnonzero((decided == k) & (np.arange(len(decided)) != o))
        d_own = np.min(np.hypot(*(centre_xy_m[mates] - centre_xy_m[o]).T))
        near = tree.query_ball_point(centre_xy_m[o], gate_m)
        rivals = [
            j for j in near if decided[j] != k and j != o and not (t0[j] <= t1[o] and t0[o] <= t1[j])
        ]  # another pass, another tree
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


def _drop_inconsistent(centre_xy_m: F64, t_mid_s: F64, label: I64, cfg: AssociationConfig) -> I64:
    """Leave out observations whose offsets from their partners disagree with their neighbours'.

    The drift is coherent over seconds: two passes that meet over several trees are offset by about
    the same vector at each of them. A pair of observations whose offset differs from the median
    offset of the other pairs seen at about the same two times (within ``consistency_window_s`` on
    both sides) by more than ``consistency_tolerance_m`` joins the wrong tree, typically a
    neighbour standing where the drift put the right one. An observation is dropped when most of its
    judged pairs are such outliers; pairs without neighbours cannot be judged and stay.
    """
    if cfg.consistency_window_s <= 0:
        return label
    a_list, b_list = [], []
    for k in np.unique(label[label >= 0]):
        members = np.flatnonzero(label == k)
        members = members[np.argsort(t_mid_s[members])]
        ia, ib = np.triu_indices(len(members), 1)
        a_list.append(members[ia])
        b_list.append(members[ib])
    if not a_list:
        return label
    a, b = np.concatenate(a_list), np.concatenate(b_list)  # t_mid[a] <= t_mid[b]
    offset = centre_xy_m[b] - centre_xy_m[a]
    times = np.column_stack([t_mid_s[a], t_mid_s[b]])
    near = cKDTree(times).query_ball_point(times, cfg.consistency_window_s, p=np.inf)
    bad = np.zeros(len(a), bool)
    judged = np.zeros(len(a), bool)
    for i, nb in enumerate(near):
        others = [j for j in nb if j != i and label[a[j]] != label[a[i]]]  # other trees only
        if len(others) < 2:
            continue
        judged[i] = True
        ref = np.median(offset[others], axis=0)
        bad[i] = np.hypot(*(offset[i] - ref)) > cfg.consistency_tolerance_m
    label = label.copy()
    obs = np.concatenate([a, b])
    n_judged = np.bincount(obs, np.concatenate([judged, judged]), minlength=len(label))
    n_bad = np.bincount(obs, np.concatenate([bad, bad]), minlength=len(label))
    drop = (n_judged > 0) & (n_bad > 0.5 * n_judged)
    label[drop & (label >= 0)] = INCONSISTENT
    for k in np.unique(label[label >= 0]):
        members = np.flatnonzero(label == k)
        if len(members) < 2:
            label[members] = UNMATCHED
    return label


def consensus_shifts(centre_xy_m: F64, radius_m: F64, t_mid_s: F64, sigma_xy_m: F64, cfg: AssociationConfig) -> F64:
    """Per-observation shifts (m, 2) that undo most of the drift before the first association.

    The drift is coherent over seconds: over a stretch of ``consensus_segment_s``, every tree of a
    pass is offset by about the same vector from where another pass saw it. So for each pair of
    stretches, the offsets between their observations within ``consensus_radius_m`` pile up at the
    true relative drift (one vote per tree) while pairings with neighbours scatter. Where a pile has
    ``consensus_min_support`` votes and no rival pile of comparable size, it is that pair's relative
    drift. One 2-D shift per stretch then follows by least squares from these relative drifts, held
    towards zero by the trajectory's reported 1-σ (the road stays put). This finds drifts larger
    than the gap between neighbours, where nearest-centre association would lock onto the wrong tree.
    """
    m = len(radius_m)
    shifts = np.zeros((m, 2))
    if cfg.consensus_segment_s <= 0 or m < 2:
        return shifts
    seg = np.floor((t_mid_s - t_mid_s.min()) / cfg.consensus_segment_s).astype(np.int64)
    n_seg = int(seg.max()) + 1
    pairs = cKDTree(centre_xy_m).query_pairs(cfg.consensus_radius_m, output_type="ndarray")
    if len(pairs) == 0:
        return shifts
    a, b = _pairs_across_stretches(pairs, seg, radius_m, cfg)
    drifts = _relative_drifts(centre_xy_m, a, b, seg, n_seg, cfg)
    if not drifts:
        return shifts
    return _stretch_shifts(drifts, seg, n_seg, sigma_xy_m)[seg]


def _pairs_across_stretches(pairs: I64, seg: I64, radius_m: F64, cfg: AssociationConfig) -> tuple[I64, I64]:
    """The pairs (a, b) of observations of two different stretches (``seg``), a's the earlier, whose
    radii agree."""
    a, b = pairs[:, 0], pairs[:, 1]
    swap = seg[a] > seg[b]
    a, b = np.where(swap, b, a), np.where(swap, a, b)
    r_a, r_b = radius_m[a], radius_m[b]
    tol = np.maximum(cfg.radius_tolerance_m, cfg.radius_tolerance_fraction * 0.5 * (r_a + r_b))
    keep = (seg[a] != seg[b]) & (np.abs(r_a - r_b) <= tol)
    return a[keep], b[keep]


def _relative_drifts(
    centre_xy_m: F64, a: I64, b: I64, seg: I64, n_seg: int, cfg: AssociationConfig
) -> list[tuple[int, int, F64, float]]:
    """(earlier stretch, later stretch, the shift of the later minus the earlier's that undoes their
    relative drift, votes) of every pair of stretches whose offsets pile up in one clear consensus."""
    out = []
    key = seg[a] * n_seg + seg[b]
    for k in np.unique(key):
        sel = np.flatnonzero(key == k)
        if len(sel) < cfg.consensus_min_support:
            continue
        delta = centre_xy_m[b[sel]] - centre_xy_m[a[sel]]
        votes = cKDTree(delta).query_ball_point(delta, cfg.consensus_tolerance_m, return_length=True)
        # One vote per observation of the earlier stretch: a tree may pair with several neighbours.
        best = int(np.argmax(votes))
        close = np.hypot(*(delta - delta[best]).T) <= cfg.consensus_tolerance_m
        support = len(np.unique(a[sel][close]))
        if support < cfg.consensus_min_support:
            continue
        rival = votes[~(np.hypot(*(delta - delta[best]).T) <= 2 * cfg.consensus_tolerance_m)]
        if len(rival) and rival.max() >= 0.6 * votes[best]:
            continue  # two piles of comparable size: a lattice-like stand, no consensus
        out.append((int(k // n_seg), int(k % n_seg), -delta[close].mean(axis=0), float(support)))
    return out


def _stretch_shifts(drifts: list[tuple[int, int, F64, float]], seg: I64, n_seg: int, sigma_xy_m: F64) -> F64:
    """(n_seg, 2) one shift per stretch by least squares: the relative drifts (weighted by votes, ~5 cm
    each) and a prior of each stretch's reported 1-sigma towards no shift."""
    sig_seg = np.array([np.median(sigma_xy_m[seg == j]) if np.any(seg == j) else 1.0 for j in range(n_seg)])
    n_rows = len(drifts) + n_seg
    A = np.zeros((n_rows, n_seg))
    y = np.zeros((n_rows, 2))
    for i, (sa, sb, d, w) in enumerate(drifts):
        sw = np.sqrt(w) / 0.05
        A[i, sb], A[i, sa] = sw, -sw
        y[i] = sw * d
    A[len(drifts) + np.arange(n_seg), np.arange(n_seg)] = 1.0 / np.maximum(sig_seg, 0.01)
    return np.asarray(np.linalg.lstsq(A, y, rcond=None)[0], dtype=np.float64)


# --- control stems: surveyed stem positions tied to the corrected stand --------------------------------
NO_STEM, AMBIGUOUS_STEM, OTHER_SIZE, NO_CONSENSUS = -1, -2, -4, -5
CONTROL_STATUS = {
    NO_STEM: "no stem",
    AMBIGUOUS_STEM: "ambiguous",
    OTHER_SIZE: "other size",
    NO_CONSENSUS: "no consensus",
}


@dataclass(frozen=True)
class ControlMatch:
    """stem : (c,) the stem each control stem is tied to, or why none: -1 no stem within
    ``control.match_m`` once the common offset is removed, -2 two or more there (or one stem claimed by
    two control stems), -4 only stems of another size there, -5 the control stems agree on no common
    offset. offset_m : (2,) control minus stems, the corrected stand's absolute offset as the control
    sees it (NaN without consensus); support : control stems that agreed on it."""

    stem: I64
    offset_m: F64
    support: int

    @property
    def n_tied(self) -> int:
        return int(np.count_nonzero(self.stem >= 0))

    def counts(self) -> dict[str, int]:
        out = {"tied": self.n_tied}
        out.update({name: int(np.count_nonzero(self.stem == code)) for code, name in CONTROL_STATUS.items()})
        return out


def match_control_stems(
    control_xy_m: F64, control_dbh_m: F64, stem_xy_m: F64, stem_dbh_m: F64, cfg: ControlConfig
) -> ControlMatch:
    """Tie surveyed stems to the stems of the corrected cloud, one to one, or leave them out.

    The corrected stand is one sharp block with a common offset of centimetres to decimetres, so the
    offsets between control stems and nearby stems of similar DBH pile up at that offset (one vote per
    control stem) while pairings with neighbours scatter; ``control.min_support`` votes make it. With
    the offset removed, a control stem is tied only where exactly one stem lies within
    ``control.match_m``: in a dense stand a guess would pull the block onto the wrong tree.
    """
    c = len(control_xy_m)
    stem = np.full(c, NO_STEM, np.int64)
    if c == 0 or len(stem_xy_m) == 0:
        return ControlMatch(stem, np.full(2, np.nan), 0)
    tol = np.maximum(cfg.dbh_tolerance_m, 0.2 * control_dbh_m)
    near = cKDTree(stem_xy_m).query_ball_point(control_xy_m, cfg.search_m)
    ctrl = np.array([i for i, ks in enumerate(near) for _ in ks], np.int64)
    cand = np.array([k for ks in near for k in ks], np.int64)
    if len(ctrl):
        same_size = np.abs(stem_dbh_m[cand] - control_dbh_m[ctrl]) <= tol[ctrl]
        ctrl, cand = ctrl[same_size], cand[same_size]
    if len(ctrl) == 0:
        near_any = np.array([len(ks) > 0 for ks in near])
        stem[near_any] = OTHER_SIZE
        return ControlMatch(stem, np.full(2, np.nan), 0)
    delta = control_xy_m[ctrl] - stem_xy_m[cand]
    close = np.hypot(delta[:, None, 0] - delta[None, :, 0], delta[:, None, 1] - delta[None, :, 1]) <= cfg.match_m
    votes = np.array([len(np.unique(ctrl[row])) for row in close])
    need = min(cfg.min_support, len(np.unique(ctrl)))
    best = int(np.argmax(votes))
    if votes[best] < need:
        return ControlMatch(np.full(c, NO_CONSENSUS, np.int64), np.full(2, np.nan), int(votes[best]))
    # The offset: per agreeing control stem its pairing nearest the pile's centre, then their median.
    agree = np.flatnonzero(close[best])
    own = [
        agree[ctrl[agree] == i][np.argmin(np.hypot(*(delta[agree[ctrl[agree] == i]] - delta[best]).T))]
        for i in np.unique(ctrl[agree])
    ]
    offset = np.median(delta[own], axis=0)
    # Ties: exactly one stem of the right size within match_m of where the offset puts each control stem.
    for i, ks in enumerate(cKDTree(stem_xy_m).query_ball_point(control_xy_m - offset, cfg.match_m)):
        ks = np.asarray(ks, np.int64)
        fits = ks[np.abs(stem_dbh_m[ks] - control_dbh_m[i]) <= tol[i]] if len(ks) else ks
        stem[i] = fits[0] if len(fits) == 1 else AMBIGUOUS_STEM if len(fits) > 1 else OTHER_SIZE if len(ks) else NO_STEM
    stems_tied, claims = np.unique(stem[stem >= 0], return_counts=True)
    stem[np.isin(stem, stems_tied[claims > 1])] = AMBIGUOUS_STEM
    return ControlMatch(stem, offset, int(len(own)))


def _relabel(label: I64) -> I64:
    out = label.copy()
    keep = label >= 0
    _, out[keep] = np.unique(label[keep], return_inverse=True)
    return out
