"""Stems the breast-height slice misses, found on the stem column (the points 1.0–4.0 m above ground).

A stem hidden at 1.3 m (few points there, too short an arc, neighbours merged) is still seen higher
up. :func:`stems_from_column` takes the column points off the stems already found and:

1. cuts them into 0.5 m layers and fits circles in each (:func:`~forestslam.geometry.circles.fit_circle`);
2. links the circles up the stem: mutually nearest in neighbouring layers, centres within a lean's
   reach, radii alike (steps 1 and 2: :mod:`.column_layers`);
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
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from ..config import SliceConfig, StemConfig
from ..geometry.circles import HUBER_FACTOR, MAX_TILT, CircleFit, arc_fraction, inside_circle
from ..geometry.cylinder import fit_tapered_axis
from ..geometry.normals import stem_surface_mask
from .column_layers import CHAIN_AGREE, CIRCULAR_RMSE, LAYER_M, MIN_LAYERS, chain_axis, layer_circles, link_layers
from .ground import GroundModel
from .quality import FROM_COLUMN, PASSES_DISAGREE, passes_disagree, quality_flags
from .slices import SlicePoints

__all__ = ["stems_from_column"]

logger = logging.getLogger(__name__)

Points2 = NDArray[np.float64]  # (n, 2) metres
Points3 = NDArray[np.float64]  # (n, 3) metres

_LAYER_SUPPORT = 5  # a column stem has >= this many inliers in MIN_LAYERS layers (>= 1.5 m of stem)
_TAPER_RANGE = (-0.10, 0.03)  # radius change per metre of height a stem may show, per metre of its radius
_TAPER_SLACK = 0.002  # ... give or take this many metres per metre (noise)
_MEASURE_TOP_M = 2.5  # a column stem is measured on its points up to this height above ground when they
# span >= _MEASURE_SPAN_M: the axis sweeps and the taper curves, nearer 1.3 m is better
_MEASURE_SPAN_M = 1.0
_COLUMN_CELL_M = 0.01  # the column is thinned to its first point in each cell of this size (x, y, z)
_SAME_STEM_M = 0.05  # a column stem this close to another stem's surface (centres < r1 + r2 + this) is that stem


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
    # 1. Circles in each layer, 2. linked up the stem into chains of >= MIN_LAYERS layers.
    circles = layer_circles(pts, cfg, slices, radius_range, rng, threshold_m)
    chains = link_layers(circles)
    known_xy = [np.array(r[:2]) for r in known_rows]
    known_r = [r[3] for r in known_rows]
    surface_xy, all_xy = cKDTree(pts.xyz_m[:, :2]), cKDTree(column.xyz_m[:, :2])
    rows: list[tuple] = []
    rejected = {"known": 0, "tests": 0}
    # 3. One tapered cylinder per chain the breast-height slice did not give, biggest chains first.
    for chain in sorted(chains, key=lambda c: -sum(circles[i][3] for i in c)):
        centre, tilt, radius, chain_h = chain_axis([circles[i] for i in chain], slices.dbh_min_m)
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
    # The points may lie 0.3 m beyond the column's heights: the ground at the stem is not below each point.
    reach = _AxisReach((lo + hi) / 2, (hi - lo) / 2 + 0.3, thr)
    cand = reach.around(surface_xy, centre, tilt, radius)
    if len(cand) < cfg.min_points:
        return None
    xy, z = pts.xyz_m[cand, :2], pts.xyz_m[cand, 2]
    cylinder = _fit_cylinder(xy, z, centre, radius, tilt, model, thr, cfg)
    if cylinder is None:
        return None
    centre, radius, tilt, taper = cylinder
    ground_z = float(model.height_at(np.array(centre[0]), np.array(centre[1])))
    h = z - ground_z - 1.3
    resid = _cylinder_residuals(xy, h, centre, radius, tilt, taper)
    inl = np.abs(resid) <= thr
    n_in = int(inl.sum())
    if n_in < cfg.min_points:
        return None
    h_in = h[inl]
    counts = np.bincount(np.floor((h_in + 1.3 - slices.dbh_min_m) / LAYER_M).clip(0).astype(np.int64))
    rmse = float(np.sqrt(np.mean(resid[inl] ** 2)))
    arc = arc_fraction(xy[inl] - np.outer(h_in, tilt), centre, cfg.arc_bin_deg)
    n_inside = _points_inside(column, all_xy, reach, centre, tilt, radius, taper, ground_z, h_in)
    layers = int(np.count_nonzero(counts >= _LAYER_SUPPORT))
    evidence = _ColumnEvidence(n_in, layers, arc, rmse, n_inside)
    if not _is_column_stem(evidence, centre, radius, tilt, taper, chain_h, chain_radius, thr, cfg):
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


@dataclass(frozen=True)
class _AxisReach:
    """How far around an axis a column stem's points may lie: the column's heights (relative to 1.3 m)
    have their middle at ``mid_m`` and reach ``half_m`` either side; ``threshold_m`` is the inlier
    threshold."""

    mid_m: float
    half_m: float
    threshold_m: float

    def around(self, tree, centre: NDArray[np.float64], tilt: NDArray[np.float64], radius: float) -> NDArray[np.int64]:
        """Indices of the points of ``tree`` (x, y) within reach of the axis at any of the column's heights."""
        thr, mid, half = self.threshold_m, self.mid_m, self.half_m
        reach = radius + np.hypot(*tilt) * half + 3 * thr + 0.05
        return np.asarray(tree.query_ball_point(centre + tilt * mid, reach), dtype=np.int64)


def _cylinder_residuals(
    xy: Points2, h: NDArray[np.float64], centre: NDArray[np.float64], radius: float, tilt: NDArray[np.float64], taper
) -> NDArray[np.float64]:
    """(n,) distance of each point from the leaning, tapering cylinder at its height ``h`` (from 1.3 m)."""
    return np.hypot(*(xy - centre - np.outer(h, tilt)).T) - (radius + taper * h)


def _fit_cylinder(
    xy: Points2,
    z: NDArray[np.float64],
    centre: NDArray[np.float64],
    radius: float,
    tilt: NDArray[np.float64],
    model: GroundModel,
    thr: float,
    cfg: StemConfig,
):
    """The tapered axis (centre, radius, tilt, taper) fitted to the points near the chain's axis, or
    None when it leaves any stem's shape. The ground at the stem, then the fit, twice: the centre moves
    the ground on a slope; each fit reweighs its inliers until they settle (at most six times)."""
    taper = 0.0
    inliers: NDArray[np.bool_] | None = None
    for _ in range(2):
        ground_z = float(model.height_at(np.array(centre[0]), np.array(centre[1])))
        h = z - ground_z - 1.3
        gate = max(2 * thr, thr + 0.02)  # generous first: the chain's axis is a few centimetres off
        for _ in range(6):
            resid = _cylinder_residuals(xy, h, centre, radius, tilt, taper)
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
    return centre, radius, tilt, taper


def _points_inside(
    column: SlicePoints,
    all_xy,
    reach: _AxisReach,
    centre: NDArray[np.float64],
    tilt: NDArray[np.float64],
    radius: float,
    taper: float,
    ground_z: float,
    h_in: NDArray[np.float64],
) -> int:
    """Opaque: every column point (surface or not) at the inliers' heights ``h_in``, inside the cylinder."""
    near = reach.around(all_xy, centre, tilt, radius)
    hh = column.xyz_m[near, 2] - ground_z - 1.3
    near, hh = near[(hh >= h_in.min()) & (hh <= h_in.max())], hh[(hh >= h_in.min()) & (hh <= h_in.max())]
    thr = reach.threshold_m
    return int(np.count_nonzero(inside_circle(column.xyz_m[near, :2], hh, centre, tilt, radius, thr, taper)))


@dataclass(frozen=True)
class _ColumnEvidence:
    """What a column cylinder's inliers show: how many, in how many layers (with >= _LAYER_SUPPORT
    each), their arc and RMSE, and the column points inside the cylinder."""

    n_inliers: int
    layers: int
    arc: float
    rmse: float
    n_inside: int


def _is_column_stem(
    ev: _ColumnEvidence,
    centre: NDArray[np.float64],
    radius: float,
    tilt: NDArray[np.float64],
    taper: float,
    chain_h: float,
    chain_radius: float,
    thr: float,
    cfg: StemConfig,
) -> bool:
    """Whether the cylinder is a stem: seen in enough layers, of stem size, a long enough arc, circular,
    opaque, tapering as stems do, and of its layer circles' radius (``chain_radius`` at ``chain_h``)."""
    logger.debug(
        "column stem at (%.2f, %.2f): d %.3f m (layers %.3f), %d inliers in %d layers, arc %.2f, "
        "rmse %.1f mm, %d inside, tilt %.3f, taper %.4f",
        centre[0],
        centre[1],
        2 * radius,
        2 * chain_radius,
        ev.n_inliers,
        ev.layers,
        ev.arc,
        1000 * ev.rmse,
        ev.n_inside,
        np.hypot(*tilt),
        taper,
    )
    return bool(
        ev.layers >= MIN_LAYERS
        and cfg.min_diameter_m <= 2 * radius <= cfg.max_diameter_m
        and ev.arc >= cfg.min_arc_fraction
        and ev.rmse <= min(cfg.max_rmse_m, CIRCULAR_RMSE * thr)
        and ev.n_inside <= cfg.max_inside_fraction * ev.n_inliers
        and _TAPER_RANGE[0] * radius - _TAPER_SLACK <= taper <= _TAPER_RANGE[1] * radius + _TAPER_SLACK
        and abs(radius + taper * chain_h - chain_radius) <= max(0.02, CHAIN_AGREE * chain_radius)
    )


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
