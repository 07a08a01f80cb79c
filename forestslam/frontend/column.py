"""Stems the breast-height slice misses, found on the stem column (the points 1.0–4.0 m above ground).

A stem hidden at 1.3 m (few points there, too short an arc, neighbours merged) is still seen higher
up. :func:`stems_from_column` takes the column points off the stems already found and:

1. cuts them into 0.5 m layers and fits circles in each (:func:`~forestslam.geometry.circles.fit_circle`);
2. links the circles up the stem: mutually nearest in neighbouring layers, centres within a lean's
   reach, radii alike;
3. where such a chain shows a stem the breast-height slice did not give, fits one leaning, tapering
   cylinder (:func:`~forestslam.geometry.cylinder.fit_tapered_axis`) to the column points near it,
   refitted on its points up to 2.5 m where they suffice (nearer breast height: the axis sweeps and the
   taper curves), and reports the stem at 1.3 m, flagged ``FROM_COLUMN``.

The evidence it needs: a circular (small residual), opaque (few points inside) surface seen in at
least three layers (≥ 1.5 m of stem) with ≥ ``min_arc_fraction`` of the circle covered; shrubs,
foliage and branches give none of these together.

A stem is a row ``(x, y, z, radius, n_points, arc_fraction, rmse, t_start, t_end, quality, tilt_xy)``,
as :func:`~forestslam.frontend.stems.fit_stems` gathers them.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from ..config import SliceConfig, StemConfig
from ..geometry.circles import HUBER_FACTOR, MAX_TILT, CircleFit, arc_fraction, fit_circle, inside_circle
from ..geometry.clusters import cluster_xy
from ..geometry.cylinder import fit_tapered_axis
from ..geometry.normals import stem_surface_mask
from .ground import GroundModel
from .quality import FROM_COLUMN, PASSES_DISAGREE, passes_disagree, quality_flags
from .slices import SlicePoints

__all__ = ["stems_from_column"]

logger = logging.getLogger(__name__)

Points2 = NDArray[np.float64]  # (n, 2) metres
Points3 = NDArray[np.float64]  # (n, 3) metres

_LAYER_M = 0.5  # the column is cut into layers of this height above the ground
_LAYER_MIN_POINTS = 10  # fewest inliers of a layer circle
_LAYER_MIN_ARC = 0.15  # smallest arc of a layer circle (the whole stem must still cover min_arc_fraction)
_LINK_M = 0.03  # layer circles are one stem when their centres lie this close, plus MAX_TILT per metre apart
_MIN_LAYERS = 3  # a column stem has >= _LAYER_SUPPORT inliers in this many layers (>= 1.5 m of stem)
_LAYER_SUPPORT = 5
_CIRCULAR_RMSE = 0.5  # a column circle's RMSE is at most this fraction of the inlier threshold: a circle
# through the arcs of two neighbouring stems, or a shrub's edge, fits worse
_TAPER_RANGE = (-0.10, 0.03)  # radius change per metre of height a stem may show, per metre of its radius
_TAPER_SLACK = 0.002  # ... give or take this many metres per metre (noise)
_CHAIN_AGREE = 0.25  # the cylinder's radius lies within this fraction (or 2 cm) of its layer circles'
_MEASURE_TOP_M = 2.5  # a column stem is measured on its points up to this height above ground when they
# span >= _MEASURE_SPAN_M: the axis sweeps and the taper curves, nearer 1.3 m is better
_MEASURE_SPAN_M = 1.0
_COLUMN_CELL_M = 0.01  # the column is thinned to its first point in each cell of this size (x, y, z)
_SAME_STEM_M = 0.05  # a column stem this close to another stem's surface (centres < r1 + r2 + this) is that stem
_MAX_STEMS_PER_CLUSTER = 3  # circles tried per cluster of a layer, one after the other


def stems_from_column(
    column: SlicePoints,
    surface_mask: NDArray[np.bool_] | None,
    known_rows: list[tuple],
    model: GroundModel,
    cfg: StemConfig,
    slices: SliceConfig,
    radius_range: tuple[float, float],
    rng: np.random.Generator,
    threshold_m: float,
    gap_s: float,
) -> list[tuple]:
    """Rows of the stems the column shows and ``known_rows`` (the breast-height slice's) lack.

    Parameters
    ----------
    column : points about 1.0–4.0 m above ground, with heights above ground (and gps_time, for the
        time span and ``PASSES_DISAGREE``).
    surface_mask : (len(column),) its stem-surface points when already known; None: computed here.
    known_rows : the stems found so far; the column points on or inside them are left out.
    model : the DTM.
    cfg, slices : stem parameters and slice heights.
    radius_range : radii of the RANSAC hypotheses.
    rng : the random generator the breast-height fits drew from (continued here).
    threshold_m : the cloud's inlier threshold.
    gap_s : pauses in gps_time longer than this separate passes.
    """
    # Off the stems already found (their axes carried up their leans), thinned to one point per 1 cm
    # cell: a spinning scanner close by puts millions of points there.
    free = np.flatnonzero(~_on_known_stems(column, known_rows, 2 * threshold_m))
    free = free[_thin(column.xyz_m[free], _COLUMN_CELL_M)]
    rest = column.subset(free)
    surface = (
        stem_surface_mask(rest.xyz_m, cfg.normal_neighbours, cfg.max_normal_z)
        if surface_mask is None
        else np.asarray(surface_mask, dtype=bool)[free]
    )
    return _column_stems(rest, surface, model, cfg, slices, radius_range, rng, threshold_m, gap_s, known_rows)


def _column_stems(
    column: SlicePoints,
    surface: NDArray[np.bool_],
    model: GroundModel,
    cfg: StemConfig,
    slices: SliceConfig,
    radius_range: tuple[float, float],
    rng: np.random.Generator,
    threshold_m: float,
    gap_s: float,
    known_rows: list[tuple],
) -> list[tuple]:
    """Rows of the stems the column shows and ``known_rows`` lack; ``column`` holds the points off the
    known stems, ``surface`` marks its stem-surface points."""
    pts = column.subset(surface)
    if len(pts) < cfg.min_points:
        return []
    # 1. Circles in each layer, 2. linked up the stem into chains of >= _MIN_LAYERS layers.
    circles = _layer_circles(pts, cfg, slices, radius_range, rng, threshold_m)
    chains = _link_layers(circles)
    known_xy = [np.array(r[:2]) for r in known_rows]
    known_r = [r[3] for r in known_rows]
    surface_xy, all_xy = cKDTree(pts.xyz_m[:, :2]), cKDTree(column.xyz_m[:, :2])
    rows: list[tuple] = []
    rejected = {"known": 0, "tests": 0}
    # 3. One tapered cylinder per chain the breast-height slice did not give, biggest chains first.
    for chain in sorted(chains, key=lambda c: -sum(circles[i][3] for i in c)):
        centre, tilt, radius, chain_h = _chain_axis([circles[i] for i in chain], slices.dbh_min_m)
        if _near_known(centre, radius, known_xy, known_r):
            rejected["known"] += 1
            continue
        row = _fit_column_stem(
            pts, column, surface_xy, all_xy, model, cfg, slices, centre, tilt, radius, chain_h, threshold_m, rng, gap_s
        )
        if row is None or _near_known(np.array(row[:2]), row[3], known_xy, known_r):
            rejected["tests"] += 1
            continue
        rows.append(row)
        known_xy.append(np.array(row[:2]))
        known_r.append(row[3])
    logger.info(
        "column: %d layer circles, %d chains; %d stems added, %d already found, %d failing the tests",
        len(circles),
        len(chains),
        len(rows),
        rejected["known"],
        rejected["tests"],
    )
    return rows


def _thin(xyz_m: Points3, cell_m: float) -> NDArray[np.int64]:
    """Sorted indices of the first point in each occupied cube of ``cell_m``."""
    if len(xyz_m) == 0:
        return np.empty(0, dtype=np.int64)
    keys = np.floor((xyz_m - xyz_m.min(axis=0)) / cell_m).astype(np.int64)
    span = keys.max(axis=0) + 1
    _, first = np.unique((keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2], return_index=True)
    return np.sort(first)


def _on_known_stems(pts: SlicePoints, rows: list[tuple], margin_m: float) -> NDArray[np.bool_]:
    """(n,) True for the points on or inside the stems of ``rows`` (axis with its tilt, radius + margin)."""
    on = np.zeros(len(pts), dtype=bool)
    if not rows or not len(pts):
        return on
    centre = np.array([r[:2] for r in rows])
    ground_z = np.array([r[2] for r in rows]) - 1.3
    radius = np.array([r[3] for r in rows]) + margin_m
    tilt = np.array([r[10] for r in rows])
    # A grid of 0.5 m cells, each listing the stems whose leaning cylinder (over the points' heights)
    # reaches into it; each point is tested against its cell's stems only.
    cell = 0.5
    origin = pts.xyz_m[:, :2].min(axis=0)
    shape = np.floor((pts.xyz_m[:, :2].max(axis=0) - origin) / cell).astype(np.int64) + 1
    h = pts.xyz_m[:, 2].min() - ground_z - 1.3, pts.xyz_m[:, 2].max() - ground_z - 1.3
    ends = np.stack([centre + tilt * h[0][:, None], centre + tilt * h[1][:, None]])
    lo = np.clip(np.floor((ends.min(axis=0) - radius[:, None] - origin) / cell).astype(np.int64), 0, shape - 1)
    hi = np.clip(np.floor((ends.max(axis=0) + radius[:, None] - origin) / cell).astype(np.int64), 0, shape - 1)
    lists: dict[tuple[int, int], list[int]] = {}
    for s, (a, b) in enumerate(zip(lo, hi)):
        for i in range(a[0], b[0] + 1):
            for j in range(a[1], b[1] + 1):
                lists.setdefault((i, j), []).append(s)
    grid = np.full((shape[0], shape[1], max(len(v) for v in lists.values())), -1, dtype=np.int32)
    for (i, j), v in lists.items():
        grid[i, j, : len(v)] = v
    ij = np.floor((pts.xyz_m[:, :2] - origin) / cell).astype(np.int64)
    cand = grid[ij[:, 0], ij[:, 1]]
    for k in range(cand.shape[1]):
        idx = np.flatnonzero(cand[:, k] >= 0)
        s = cand[idx, k]
        hh = pts.xyz_m[idx, 2] - ground_z[s] - 1.3
        on[idx[np.hypot(*(pts.xyz_m[idx, :2] - centre[s] - tilt[s] * hh[:, None]).T) <= radius[s]]] = True
    return on


def _layer_circles(
    pts: SlicePoints,
    cfg: StemConfig,
    slices: SliceConfig,
    radius_range: tuple[float, float],
    rng: np.random.Generator,
    threshold_m: float,
) -> list[tuple[int, NDArray[np.float64], float, int]]:
    """(layer, centre at the layer's middle, radius, inliers) of the circles in each layer of the column."""
    hag = pts.height_above_ground_m
    layer = np.floor((hag - slices.dbh_min_m) / _LAYER_M).astype(np.int64)
    fit_args: dict[str, Any] = dict(
        threshold_m=threshold_m,
        iterations=cfg.ransac_iterations,
        radius_range_m=radius_range,
        bin_deg=cfg.arc_bin_deg,
        adaptive_threshold=False,
        rng=rng,
    )
    out = []
    for k in np.unique(layer[layer >= 0]):
        idx = np.flatnonzero(layer == k)
        middle = slices.dbh_min_m + (k + 0.5) * _LAYER_M
        xy, h = pts.xyz_m[idx, :2], hag[idx] - middle
        labels = cluster_xy(xy, cfg.cluster_eps_m, cfg.cluster_min_samples)
        pending = [(np.flatnonzero(labels == lab), False) for lab in np.unique(labels[labels >= 0])]
        while pending:
            members, was_split = pending.pop()
            # Circles one after the other; a cluster giving no circle is split at half the eps once:
            # neighbouring stems a few centimetres apart merge, and one circle drawn through both fails.
            remaining, found = members, 0
            for _ in range(_MAX_STEMS_PER_CLUSTER):
                if len(remaining) < _LAYER_MIN_POINTS:
                    break
                fit = fit_circle(xy[remaining], height_m=h[remaining], **fit_args)
                if fit is None or not (
                    fit.n_inliers >= _LAYER_MIN_POINTS
                    and fit.arc_fraction >= _LAYER_MIN_ARC
                    and fit.rmse_m <= _CIRCULAR_RMSE * fit.threshold_m
                    and fit.inside_fraction <= cfg.max_inside_fraction
                    and cfg.min_diameter_m / 2 <= 2 * fit.radius_m <= cfg.max_diameter_m
                ):
                    break
                out.append((int(k), fit.centre_xy_m, fit.radius_m, fit.n_inliers))
                found += 1
                shift = np.outer(h[remaining], fit.tilt_xy)
                resid = np.hypot(*(xy[remaining] - fit.centre_xy_m - shift).T) - fit.radius_m
                remaining = remaining[resid > fit.threshold_m]
            if found == 0 and not was_split and len(members) >= 2 * _LAYER_MIN_POINTS:
                sub = cluster_xy(xy[members], cfg.cluster_eps_m / 2, cfg.cluster_min_samples)
                if len(np.unique(sub[sub >= 0])) > 1:
                    pending.extend((members[sub == lab], True) for lab in np.unique(sub[sub >= 0]))
    return out


def _link_layers(circles: list[tuple[int, NDArray[np.float64], float, int]]) -> list[list[int]]:
    """Chains of layer circles that are one stem: mutually nearest in neighbouring layers (one layer
    may be skipped), centres within the largest lean's reach, radii alike; >= _MIN_LAYERS layers."""
    n = len(circles)
    if n == 0:
        return []
    layer = np.array([c[0] for c in circles])
    centre = np.array([c[1] for c in circles])
    radius = np.array([c[2] for c in circles])
    parent = np.arange(n)

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    def nearest(i, target_layer):
        cand = np.flatnonzero(layer == target_layer)
        if len(cand) == 0:
            return -1
        d = np.hypot(*(centre[cand] - centre[i]).T)
        gate = _LINK_M + MAX_TILT * abs(target_layer - layer[i]) * _LAYER_M
        alike = np.abs(radius[cand] - radius[i]) <= np.maximum(0.02, _CHAIN_AGREE * np.maximum(radius[cand], radius[i]))
        ok = (d <= gate) & alike
        return int(cand[ok][np.argmin(d[ok])]) if ok.any() else -1

    for i in range(n):
        for step in (1, 2):
            j = nearest(i, layer[i] + step)
            if j >= 0 and nearest(j, layer[i]) == i:
                parent[root(i)] = root(j)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(root(i), []).append(i)
    return [g for g in groups.values() if len(np.unique(layer[g])) >= _MIN_LAYERS]


def _chain_axis(
    circles: list[tuple[int, NDArray[np.float64], float, int]], base_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], float, float]:
    """Centre at 1.3 m above ground, tilt, radius and its height above 1.3 m of a chain of layer circles
    (weighted by inliers); layer k's middle lies ``base_m + (k + 0.5)·_LAYER_M`` above ground."""
    h = np.array([base_m + _LAYER_M * (c[0] + 0.5) - 1.3 for c in circles])
    c = np.array([c[1] for c in circles])
    w = np.array([c[3] for c in circles], dtype=np.float64)
    sw = np.sqrt(w)
    coef, *_ = np.linalg.lstsq(np.column_stack([np.ones(len(h)), h]) * sw[:, None], c * sw[:, None], rcond=None)
    return coef[0], coef[1], float(np.median([c[2] for c in circles])), float(np.average(h, weights=w))


def _near_known(centre: NDArray[np.float64], radius: float, known_xy: list, known_r: list) -> bool:
    """Whether a stem at ``centre`` overlaps one already found (two stems cannot overlap)."""
    if not known_xy:
        return False
    d = np.hypot(*(np.asarray(known_xy) - centre).T)
    return bool(np.any(d < np.asarray(known_r) + radius + _SAME_STEM_M))


def _fit_column_stem(
    pts: SlicePoints,
    column: SlicePoints,
    surface_xy,
    all_xy,
    model: GroundModel,
    cfg: StemConfig,
    slices: SliceConfig,
    centre: NDArray[np.float64],
    tilt: NDArray[np.float64],
    radius: float,
    chain_h: float,
    threshold_m: float,
    rng: np.random.Generator,
    gap_s: float,
):
    """One leaning, tapering cylinder fitted to the column's stem-surface points ``pts`` near an axis
    (centre at 1.3 m, tilt, radius at ``chain_h`` above 1.3 m: its layer circles') → a row as
    :func:`stems_from_column`'s, or None when a test fails."""
    thr = threshold_m
    chain_radius = radius
    hag = column.height_above_ground_m
    lo, hi = float(hag.min()) - 1.3, float(hag.max()) - 1.3  # the column's heights, relative to 1.3 m
    mid, half = (lo + hi) / 2, (hi - lo) / 2 + 0.3  # (+0.3 m: the ground at the stem is not below each point)

    def around(tree, c, t, r):
        return np.asarray(tree.query_ball_point(c + t * mid, r + np.hypot(*t) * half + 3 * thr + 0.05), dtype=np.int64)

    cand = around(surface_xy, centre, tilt, radius)
    if len(cand) < cfg.min_points:
        return None
    xy, z = pts.xyz_m[cand, :2], pts.xyz_m[cand, 2]
    taper = 0.0
    inliers: NDArray[np.bool_] | None = None
    for _ in range(2):  # the ground at the stem, then the fit, twice: the centre moves the ground on a slope
        ground_z = float(model.height_at(np.array(centre[0]), np.array(centre[1])))
        h = z - ground_z - 1.3
        gate = max(2 * thr, thr + 0.02)  # generous first: the chain's axis is a few centimetres off
        for _ in range(6):
            resid = np.hypot(*(xy - centre - np.outer(h, tilt)).T) - (radius + taper * h)
            sel = np.abs(resid) <= gate
            if (inliers is not None and np.array_equal(sel, inliers)) or sel.sum() < cfg.min_points:
                break
            inliers = sel
            centre, radius, tilt, taper = fit_tapered_axis(
                xy[sel], h[sel], centre, radius, tilt, taper, huber_m=HUBER_FACTOR * thr
            )
            if not (np.all(np.isfinite(centre)) and radius > 0 and np.hypot(*tilt) <= MAX_TILT):
                return None
            gate = thr
    ground_z = float(model.height_at(np.array(centre[0]), np.array(centre[1])))
    h = z - ground_z - 1.3
    resid = np.hypot(*(xy - centre - np.outer(h, tilt)).T) - (radius + taper * h)
    inl = np.abs(resid) <= thr
    n_in = int(inl.sum())
    if n_in < cfg.min_points:
        return None
    h_in = h[inl]
    counts = np.bincount(np.floor((h_in + 1.3 - slices.dbh_min_m) / _LAYER_M).clip(0).astype(np.int64))
    rmse = float(np.sqrt(np.mean(resid[inl] ** 2)))
    arc = arc_fraction(xy[inl] - np.outer(h_in, tilt), centre, cfg.arc_bin_deg)
    # Opaque: every column point (surface or not) at the inliers' heights, inside the cylinder.
    near = around(all_xy, centre, tilt, radius)
    hh = column.xyz_m[near, 2] - ground_z - 1.3
    near, hh = near[(hh >= h_in.min()) & (hh <= h_in.max())], hh[(hh >= h_in.min()) & (hh <= h_in.max())]
    n_inside = int(np.count_nonzero(inside_circle(column.xyz_m[near, :2], hh, centre, tilt, radius, thr, taper)))
    logger.debug(
        "column stem at (%.2f, %.2f): d %.3f m (layers %.3f), %d inliers in %d layers, arc %.2f, "
        "rmse %.1f mm, %d inside, tilt %.3f, taper %.4f",
        centre[0],
        centre[1],
        2 * radius,
        2 * chain_radius,
        n_in,
        np.count_nonzero(counts >= _LAYER_SUPPORT),
        arc,
        1000 * rmse,
        n_inside,
        np.hypot(*tilt),
        taper,
    )
    if not (
        np.count_nonzero(counts >= _LAYER_SUPPORT) >= _MIN_LAYERS
        and cfg.min_diameter_m <= 2 * radius <= cfg.max_diameter_m
        and arc >= cfg.min_arc_fraction
        and rmse <= min(cfg.max_rmse_m, _CIRCULAR_RMSE * thr)
        and n_inside <= cfg.max_inside_fraction * n_in
        and _TAPER_RANGE[0] * radius - _TAPER_SLACK <= taper <= _TAPER_RANGE[1] * radius + _TAPER_SLACK
        and abs(radius + taper * chain_h - chain_radius) <= max(0.02, _CHAIN_AGREE * chain_radius)
    ):
        return None
    centre, radius, tilt, taper = _measure_low(xy, h, inl, centre, radius, tilt, taper, thr, cfg)
    quality = FROM_COLUMN | int(quality_flags(arc, rmse, n_in, cfg.max_rmse_m, cfg.min_points))
    t0 = t1 = np.nan
    if pts.gps_time_s is not None:
        times = pts.gps_time_s[cand][inl]
        t0, t1 = float(times.min()), float(times.max())
        # Passes compared at 1.3 m: each inlier carried along the axis and scaled to the radius there.
        q = centre + (xy[inl] - centre - np.outer(h_in, tilt)) * (radius / (radius + taper * h_in))[:, None]
        at_13 = CircleFit(centre, radius, rmse, np.ones(n_in, bool), arc, threshold_m=thr)
        if passes_disagree(q, times, at_13, cfg, rng, gap_s):
            quality |= PASSES_DISAGREE
    return (float(centre[0]), float(centre[1]), ground_z + 1.3, float(radius), n_in, arc, rmse, t0, t1, quality, tilt)


def _measure_low(
    xy: Points2,
    h: NDArray[np.float64],
    inliers: NDArray[np.bool_],
    centre: NDArray[np.float64],
    radius: float,
    tilt: NDArray[np.float64],
    taper: float,
    thr: float,
    cfg: StemConfig,
):
    """The cylinder refitted on its inliers up to ``_MEASURE_TOP_M`` above ground (heights ``h`` relative
    to 1.3 m) when they are enough and span ``_MEASURE_SPAN_M``; else the cylinder given."""
    top = _MEASURE_TOP_M - 1.3
    sel = inliers & (h <= top)
    if sel.sum() < cfg.min_points or np.ptp(h[sel]) < _MEASURE_SPAN_M:
        return centre, radius, tilt, taper
    c, r, t, k = centre, radius, tilt, taper
    for _ in range(4):
        c, r, t, k = fit_tapered_axis(xy[sel], h[sel], c, r, t, k, huber_m=HUBER_FACTOR * thr)
        if not (np.all(np.isfinite(c)) and r > 0 and np.hypot(*t) <= MAX_TILT):
            return centre, radius, tilt, taper
        new = (np.abs(np.hypot(*(xy - c - np.outer(h, t)).T) - (r + k * h)) <= thr) & (h <= top)
        if np.array_equal(new, sel) or new.sum() < cfg.min_points:
            break
        sel = new
    return c, r, t, k
