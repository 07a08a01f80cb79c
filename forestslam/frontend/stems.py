"""Stems: circles fitted to a horizontal slice of the stems (Kukko et al. 2017), with DBH at 1.3 m.

The steps, each a plain function:

1. :func:`~forestslam.geometry.normals.stem_surface_mask` keeps the points whose surface normal is
   near-horizontal: bark seen by the scanner; foliage, shrubs and ground scatter their normals and lose
   most of their points here.
2. :func:`~forestslam.geometry.clusters.cluster_xy` groups the survivors in x, y with DBSCAN, on
   occupied 2 cm cells so that a dense cloud costs no more than a sparse one.
3. :func:`~forestslam.geometry.circles.fit_circle` per cluster: an algebraic fit (Taubin) of minimal
   samples inside RANSAC finds the consensus, then a geometric Levenberg–Marquardt fit refines centre
   and radius on the inliers, optionally with a leaning axis; one inlier threshold for the whole cloud
   comes from the noise of its largest stems (:func:`~forestslam.geometry.circles.noise_threshold`).
4. :func:`fit_stems` keeps the circles with diameter ≥ ``min_diameter_m`` and arc coverage ≥
   ``min_arc_fraction`` (:func:`~forestslam.geometry.circles.arc_fraction`), few outliers and a small
   residual, and measures DBH on the 1.0–1.6 m slice with the centre at 1.3 m above the ground at the
   stem; :mod:`.quality` flags what is worth a remark.
5. Optionally, the taller stem as evidence (``fit_stems(..., column=...)``, the points 1.0–4.0 m above
   ground): where the column shows a stem the breast-height slice did not give, one leaning, tapering
   cylinder is fitted to it and the stem reported at 1.3 m, flagged ``FROM_COLUMN`` (:mod:`.column`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..config import SliceConfig, StemConfig
from ..geometry.circles import NOISE_GROUPS, CircleFit, fit_circle, inside_circle, noise_threshold, radius_search_range
from ..geometry.clusters import cluster_xy
from ..geometry.normals import stem_surface_mask
from .column import stems_from_column
from .ground import GroundModel
from .quality import PASSES_DISAGREE, passes_disagree, quality_flags
from .slices import SlicePoints

__all__ = ["StemFits", "fit_stems"]

logger = logging.getLogger(__name__)

Points2 = NDArray[np.float64]  # (n, 2) metres

_MAX_STEMS_PER_CLUSTER = 3  # circles tried per cluster, one after the other


@dataclass(frozen=True)
class StemFits:
    """Stems found in a cloud: one row per stem, local coordinates around ``origin_m``.

    Attributes
    ----------
    id : (n,) int64, 1, 2, … in the order found.
    x_m, y_m : (n,) stem centre at 1.3 m above the ground at the stem, local metres.
    z_m : (n,) height of that centre (ground + 1.3 m), local metres.
    radius_m, dbh_m : (n,) radius and diameter at breast height, metres.
    n_points : (n,) inlier points of the circle.
    arc_fraction : (n,) fraction of the circle covered, 0–1.
    rmse_m : (n,) RMS distance of the inliers from the circle.
    t_start_s, t_end_s : (n,) time span of the inlier points (NaN without gps_time).
    quality : (n,) uint8 bit flags, 0 = nothing to remark; bits in :data:`~forestslam.frontend.quality.QUALITY_FLAGS`.
    origin_m : (3,) local origin in world metres.
    """

    id: NDArray[np.int64]
    x_m: NDArray[np.float64]
    y_m: NDArray[np.float64]
    z_m: NDArray[np.float64]
    radius_m: NDArray[np.float64]
    dbh_m: NDArray[np.float64]
    n_points: NDArray[np.int64]
    arc_fraction: NDArray[np.float64]
    rmse_m: NDArray[np.float64]
    t_start_s: NDArray[np.float64]
    t_end_s: NDArray[np.float64]
    quality: NDArray[np.uint8]
    origin_m: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        n = len(self.id)
        for f in self.__dataclass_fields__:
            a = np.array(getattr(self, f))
            if f != "origin_m" and a.shape != (n,):
                raise ValueError(f"StemFits.{f} has shape {a.shape}, expected ({n},)")
            a.setflags(write=False)
            object.__setattr__(self, f, a)

    def __len__(self) -> int:
        return int(self.id.shape[0])

    @property
    def xy_m(self) -> Points2:
        """(n, 2) centres, local metres."""
        return np.column_stack([self.x_m, self.y_m])

    def columns(self) -> dict[str, NDArray]:
        """Name → column, in the order of the stem table (``id, x, y, z, dbh`` first; local metres)."""
        return {
            "id": self.id,
            "x": self.x_m,
            "y": self.y_m,
            "z": self.z_m,
            "dbh": self.dbh_m,
            "radius": self.radius_m,
            "n_points": self.n_points,
            "arc_fraction": self.arc_fraction,
            "rmse": self.rmse_m,
            "t_start": self.t_start_s,
            "t_end": self.t_end_s,
            "quality": self.quality,
        }

    @staticmethod
    def empty(origin_m=None) -> "StemFits":
        f, i = np.empty(0), np.empty(0, np.int64)
        return StemFits(
            i,
            f,
            f,
            f,
            f,
            f,
            i,
            f,
            f,
            f,
            f,
            np.empty(0, np.uint8),
            np.zeros(3) if origin_m is None else np.asarray(origin_m, dtype=np.float64),
        )


def fit_stems(
    dbh_slice: SlicePoints,
    model: GroundModel,
    cfg: StemConfig | None = None,
    slices: SliceConfig | None = None,
    origin_m=None,
    gap_s: float = 1.0,
    surface_mask: NDArray[np.bool_] | None = None,
    column: SlicePoints | None = None,
    column_surface_mask: NDArray[np.bool_] | None = None,
) -> StemFits:
    """Stems and their DBH from the points of the breast-height slice.

    Parameters
    ----------
    dbh_slice : points between about ``slices.dbh_min_m`` and ``slices.dbh_max_m`` above ground
        (a wider band is fine: each stem's points are cut again at the ground below its centre).
    model : the DTM.
    cfg : stem detection parameters; defaults when None.
    slices : slice heights; defaults when None.
    origin_m : (3,) local origin of the points in world metres, stored in the result.
    gap_s : pauses in gps_time longer than this separate passes (for the ``PASSES_DISAGREE`` flag).
    surface_mask : (n,) the slice's stem-surface points
        (:func:`~forestslam.geometry.normals.stem_surface_mask`) when already known, e.g. from the same
        slice before a trajectory correction moved it: normals are local to a pass, and a pass moves
        rigidly.
    column : optional points of the taller stem, about 1.0–4.0 m above ground (with gps_time and
        heights above ground, as :func:`~forestslam.frontend.slices.extract_slice` gives them). Where the
        column shows a stem that the breast-height slice did not give (too few points there, too
        short an arc, neighbours merged), the stem is fitted on the column with a leaning axis and a
        linear taper and reported at 1.3 m, flagged ``FROM_COLUMN`` (:mod:`.column`); its
        ``n_points``, ``arc_fraction`` and ``rmse_m`` are those of the whole column's fit, its centre and
        DBH come from the fit's inliers up to 2.5 m. None: the breast-height slice alone, exactly as
        without this argument.
    column_surface_mask : (len(column),) the column's stem-surface points when already known.

    Returns
    -------
    StemFits
        Stems whose circle passes every test: diameter in [min, max], arc ≥ ``min_arc_fraction``,
        points inside the circle ≤ ``max_inside_fraction`` of the inliers, RMSE ≤ ``max_rmse_m``,
        ≥ ``min_points`` inliers.
        Stems from the column follow those found in the breast-height slice (whose ids are as without it).
    """
    cfg = cfg if cfg is not None else StemConfig()
    slices = slices if slices is not None else SliceConfig()
    origin = np.zeros(3) if origin_m is None else np.asarray(origin_m, dtype=np.float64)
    if len(dbh_slice) < cfg.min_points and (column is None or len(column) < cfg.min_points):
        return StemFits.empty(origin)
    # 1. Stem surface only, 2. clusters in x, y.
    pts, clusters = _surface_clusters(dbh_slice, surface_mask, cfg)
    # Every slice point, filtered or not, counts when looking inside a circle: shrubs and foliage
    # put returns inside the circles drawn through their edges, opaque stems do not.
    from scipy.spatial import cKDTree

    all_xy = cKDTree(dbh_slice.xyz_m[:, :2])
    rng = np.random.default_rng(0)
    radius_range = radius_search_range(cfg.min_diameter_m, cfg.max_diameter_m)
    # 3. The cloud's noise sets one inlier threshold for all its stems: adapted per cluster, a
    #    threshold would also widen for shrubs and let them pass as rough stems.
    threshold_m = _cloud_threshold(pts, clusters, cfg, slices, radius_range, rng)
    ctx = _SliceFit(model, cfg, slices, radius_range, rng, all_xy, dbh_slice.xyz_m[:, 2], threshold_m, gap_s)
    # 3-4. Circles per cluster, kept when they pass the tests.
    rows = _slice_stems(pts, clusters, ctx)
    # 5. The taller stem as evidence where the breast-height slice gave no stem.
    if column is not None:
        if column_surface_mask is not None and len(column_surface_mask) != len(column):
            raise ValueError(
                f"column_surface_mask has {len(column_surface_mask)} entries for a column of {len(column)} points"
            )
        rows += stems_from_column(
            column, column_surface_mask, rows, model, cfg, slices, radius_range, rng, threshold_m, gap_s
        )
    return _stem_table(rows, origin)


def _surface_clusters(
    dbh_slice: SlicePoints, surface_mask: NDArray[np.bool_] | None, cfg: StemConfig
) -> tuple[SlicePoints, list[NDArray[np.int64]]]:
    """Steps 1 and 2: the slice's stem-surface points (``surface_mask``, or computed here) and their
    clusters in x, y (indices into them; DBSCAN noise left out)."""
    surface = (
        stem_surface_mask(dbh_slice.xyz_m, cfg.normal_neighbours, cfg.max_normal_z)
        if surface_mask is None
        else np.asarray(surface_mask, dtype=bool)
    )
    if len(surface) != len(dbh_slice):
        raise ValueError(f"surface_mask has {len(surface)} entries for a slice of {len(dbh_slice)} points")
    pts = dbh_slice.subset(surface)
    labels = cluster_xy(pts.xyz_m[:, :2], cfg.cluster_eps_m, cfg.cluster_min_samples)
    order = np.argsort(labels, kind="stable")
    bounds = np.flatnonzero(np.diff(labels[order])) + 1
    return pts, [m for m in np.split(order, bounds) if len(m) and labels[m[0]] >= 0]


@dataclass(frozen=True)
class _SliceFit:
    """What every cluster's circles share: the DTM, the parameters, the RANSAC radii and generator (one
    for the whole slice, drawn from in order), every slice point (x, y tree and heights: to look
    inside circles), the cloud's inlier threshold and the gap that separates passes."""

    model: GroundModel
    cfg: StemConfig
    slices: SliceConfig
    radius_range: tuple[float, float]
    rng: np.random.Generator
    all_xy: Any  # scipy.spatial.cKDTree
    all_z: NDArray[np.float64]
    threshold_m: float
    gap_s: float

    def fit_args(self) -> dict[str, Any]:
        """The keyword arguments of :func:`~forestslam.geometry.circles.fit_circle` for the slice's stems."""
        return dict(
            threshold_m=self.threshold_m,
            iterations=self.cfg.ransac_iterations,
            radius_range_m=self.radius_range,
            bin_deg=self.cfg.arc_bin_deg,
            adaptive_threshold=False,
            rng=self.rng,
        )


def _slice_stems(pts: SlicePoints, clusters: list[NDArray[np.int64]], ctx: _SliceFit) -> list[tuple]:
    """Steps 3 and 4: the rows of the stems found in the clusters of the slice's surface points ``pts``."""
    rows: list[tuple] = []
    rejected = {"points": 0, "fit": 0, "tests": 0}
    for members in clusters:
        # Clusters may hold more than one stem (neighbours closer than eps): fit circles one after
        # the other, each on the points the previous ones did not explain.
        remaining = members
        for _ in range(_MAX_STEMS_PER_CLUSTER):
            if len(remaining) < ctx.cfg.min_points:
                rejected["points"] += 1
                break
            row, used = _fit_one_stem(pts.subset(remaining), ctx)
            if row is None:
                rejected["fit"] += 1
                break
            if row == "rejected":
                rejected["tests"] += 1
                break
            rows.append(row)
            remaining = remaining[~used]
    logger.info(
        "stems: %d kept; clusters rejected: %d too small, %d without a circle, %d failing the tests",
        len(rows),
        rejected["points"],
        rejected["fit"],
        rejected["tests"],
    )
    return rows


def _stem_table(rows: list[tuple], origin: NDArray[np.float64]) -> StemFits:
    """The stems of ``rows`` (as :func:`_fit_one_stem` gives them), numbered 1, 2, … in order."""
    if not rows:
        return StemFits.empty(origin)
    cols = list(zip(*rows))
    return StemFits(
        id=np.arange(1, len(rows) + 1, dtype=np.int64),
        x_m=np.array(cols[0]),
        y_m=np.array(cols[1]),
        z_m=np.array(cols[2]),
        radius_m=np.array(cols[3]),
        dbh_m=2 * np.array(cols[3]),
        n_points=np.array(cols[4], dtype=np.int64),
        arc_fraction=np.array(cols[5]),
        rmse_m=np.array(cols[6]),
        t_start_s=np.array(cols[7]),
        t_end_s=np.array(cols[8]),
        quality=np.array(cols[9], dtype=np.uint8),
        origin_m=origin,
    )


def _cloud_threshold(
    pts: SlicePoints,
    clusters: list[NDArray[np.int64]],
    cfg: StemConfig,
    slices: SliceConfig,
    radius_range: tuple[float, float],
    rng: np.random.Generator,
) -> float:
    """The inlier threshold for this cloud: the breast-height band of its largest clusters measures the
    noise, on the circles of stem size seen on half their circumference or more."""

    def arcs():
        for members in sorted(clusters, key=len, reverse=True)[:NOISE_GROUPS]:
            hag = pts.height_above_ground_m[members]
            sel = members[(hag >= slices.dbh_min_m) & (hag < slices.dbh_max_m)]
            if len(sel) >= cfg.min_points:
                yield pts.xyz_m[sel, :2], pts.height_above_ground_m[sel] - 1.3

    threshold, measured = noise_threshold(
        arcs(),
        threshold_m=cfg.ransac_threshold_m,
        iterations=cfg.ransac_iterations,
        radius_range_m=radius_range,
        bin_deg=cfg.arc_bin_deg,
        min_points=cfg.min_points,
        min_arc_fraction=0.5,
        diameter_range_m=(cfg.min_diameter_m, cfg.max_diameter_m),
        rng=rng,
    )
    logger.info(
        "stem inlier threshold %.1f mm from %d clusters (configured minimum %.1f mm)",
        1000 * threshold,
        measured,
        1000 * cfg.ransac_threshold_m,
    )
    return threshold


def _fit_one_stem(pts: SlicePoints, ctx: _SliceFit):
    """One cluster → (row, used) with row = (x, y, z, r, n, arc, rmse, t0, t1, quality, tilt), None (no
    circle) or "rejected"; ``used`` (n,) marks the points the circle explains (inliers and inside)."""
    used = np.zeros(len(pts), dtype=bool)
    located = _breast_height_circle(pts, ctx)
    if located is None:
        return None, used
    fit, ground_z, h_all, band = located
    resid = np.hypot(*(pts.xyz_m[:, :2] - fit.centre_xy_m - np.outer(h_all - 1.3, fit.tilt_xy)).T) - fit.radius_m
    used = resid <= fit.threshold_m
    if not _passes_stem_tests(fit, _points_inside(fit, ground_z, ctx), ctx.cfg):
        return "rejected", used
    return _stem_row(pts, band, fit, ground_z, ctx), used


def _breast_height_circle(
    pts: SlicePoints, ctx: _SliceFit
) -> tuple[CircleFit, float, NDArray[np.float64], NDArray[np.int64]] | None:
    """The circle of a cluster's points ``pts`` in the breast-height band above the ground at the stem:
    (circle, ground height at its centre, every point's height above it, the band's points), or None."""
    cfg, slices, fit_args = ctx.cfg, ctx.slices, ctx.fit_args()
    # First circle on the band above the ground below each point, only to locate the stem.
    hag = pts.height_above_ground_m
    sel = np.flatnonzero((hag >= slices.dbh_min_m) & (hag < slices.dbh_max_m))
    if len(sel) < cfg.min_points:
        return None
    first = fit_circle(pts.xyz_m[sel, :2], height_m=hag[sel] - 1.3, **fit_args)
    if first is None:
        return None
    # Then heights above the ground *at the stem*, not below each point: on a slope the ground under
    # the uphill and downhill sides of a thick stem differs by decimetres.
    ground_z = float(ctx.model.height_at(np.array(first.centre_xy_m[0]), np.array(first.centre_xy_m[1])))
    h_all = pts.xyz_m[:, 2] - ground_z
    band = np.flatnonzero((h_all >= slices.dbh_min_m) & (h_all < slices.dbh_max_m))
    if len(band) < cfg.min_points:
        return None
    fit = fit_circle(pts.xyz_m[band, :2], height_m=h_all[band] - 1.3, **fit_args)
    if fit is None:
        return None
    return fit, ground_z, h_all, band


def _points_inside(fit: CircleFit, ground_z: float, ctx: _SliceFit) -> int:
    """Slice points (surface or not) in the breast-height band inside the circle, at each point's own
    height (the axis may lean)."""
    slices = ctx.slices
    tilt_reach = float(np.hypot(*fit.tilt_xy)) * max(slices.dbh_max_m - 1.3, 1.3 - slices.dbh_min_m)
    near = np.asarray(ctx.all_xy.query_ball_point(fit.centre_xy_m, fit.radius_m + tilt_reach), dtype=np.int64)
    near_h = ctx.all_z[near] - ground_z
    near = near[(near_h >= slices.dbh_min_m) & (near_h < slices.dbh_max_m)]
    near_h = ctx.all_z[near] - ground_z
    inside = inside_circle(
        ctx.all_xy.data[near], near_h - 1.3, fit.centre_xy_m, fit.tilt_xy, fit.radius_m, fit.threshold_m
    )
    return int(np.count_nonzero(inside))


def _passes_stem_tests(fit: CircleFit, n_inside: int, cfg: StemConfig) -> bool:
    """Step 4's tests: diameter, arc, few points inside, RMSE, inliers."""
    d = 2 * fit.radius_m
    return bool(
        cfg.min_diameter_m <= d <= cfg.max_diameter_m
        and fit.arc_fraction >= cfg.min_arc_fraction
        and n_inside <= cfg.max_inside_fraction * fit.n_inliers
        and fit.rmse_m <= cfg.max_rmse_m
        and fit.n_inliers >= cfg.min_points
    )


def _stem_row(pts: SlicePoints, band: NDArray[np.int64], fit: CircleFit, ground_z: float, ctx: _SliceFit) -> tuple:
    """A stem's row, with its quality flags and the time span of its inliers (band points ``band``)."""
    cfg = ctx.cfg
    quality = int(quality_flags(fit.arc_fraction, fit.rmse_m, fit.n_inliers, cfg.max_rmse_m, cfg.min_points))
    t0 = t1 = np.nan
    if pts.gps_time_s is not None:
        times = pts.gps_time_s[band]
        t_in = times[fit.inliers]
        t0, t1 = float(t_in.min()), float(t_in.max())
        if passes_disagree(pts.xyz_m[band, :2], times, fit, cfg, ctx.rng, ctx.gap_s):
            quality |= PASSES_DISAGREE
    return (
        float(fit.centre_xy_m[0]),
        float(fit.centre_xy_m[1]),
        ground_z + 1.3,
        fit.radius_m,
        fit.n_inliers,
        fit.arc_fraction,
        fit.rmse_m,
        t0,
        t1,
        quality,
        fit.tilt_xy,
    )
