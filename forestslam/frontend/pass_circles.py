"""One circle per pass over each stem candidate, in one band of the stem column: what
:mod:`.observations` builds its table from.

The band's stem-surface points are clustered generously into candidates; each candidate is split
where its points pause in time (passes), a pass tightly in space (neighbouring stems it joined), and a
long pass into pieces one pose can hold (:func:`candidate_passes`). Every pass then gets its own
circle, a few one after the other when neighbours share it (:func:`pass_circles`); a pass that saw only
a sliver of a stem borrows the radius of the nearest observation and fits its centre alone
(:func:`borrowed_radius_circles`).

An observation is a tuple ``(candidate, point indices, inlier mask, CircleFit, borrowed radius)``: the
points of its pass within three inlier thresholds of its circle (indices into the band's surface
points), which of them are inliers, its circle, and whether the radius came from a neighbour.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from ..config import ObservationConfig, StemConfig
from ..geometry.circles import (
    HUBER_FACTOR,
    NOISE_GROUPS,
    CircleFit,
    arc_fraction,
    fit_circle,
    fit_circle_geometric,
    inside_circle,
    noise_threshold,
)
from ..geometry.clusters import cluster_xy, connected_parts, split_by_time_gaps
from ..geometry.pose import Trajectory
from .slices import SlicePoints

__all__ = ["BandFit", "band_threshold", "borrowed_radius_circles", "candidate_passes", "pass_circles"]

_MAX_CIRCLES_PER_PASS = 3  # a generous candidate may hold neighbouring stems seen in one pass
_OWN_FACTOR = 3.0  # an observation keeps the points of its pass within this many thresholds
_PRIOR_MIN_INLIER_FRACTION = 0.7  # a borrowed-radius arc must explain most of its pass

#: (candidate, rows of the band's surface points): one pass over one stem candidate
Pass = tuple[int, NDArray[np.int64]]


def candidate_passes(pts: SlicePoints, cfg: ObservationConfig, stem_cfg: StemConfig) -> list[Pass]:
    """The passes over the stem candidates of a band's stem-surface points ``pts`` (with times): generous
    clusters in x, y, split where their points pause in time, then tightly in space, then cut in time."""
    point_times = pts.gps_time_s
    assert point_times is not None  # observations() refuses a column without times
    labels = cluster_xy(pts.xyz_m[:, :2], cfg.cluster_eps_m, stem_cfg.cluster_min_samples)
    order = np.argsort(labels, kind="stable")
    groups = np.split(order, np.flatnonzero(np.diff(labels[order])) + 1)
    passes: list[Pass] = []
    for members in groups:
        if len(members) < cfg.min_points or labels[members[0]] < 0:
            continue
        for run in split_by_time_gaps(point_times[members], cfg.gap_s):
            if len(run) < cfg.min_points:
                continue
            # Within one pass the georeferencing barely moves (a stem is swept in ~0.2 s), so a tight
            # spatial split separates neighbouring stems the generous candidate joined, arcs intact.
            idx = members[run]
            for part in connected_parts(pts.xyz_m[idx, :2], stem_cfg.cluster_eps_m):
                if len(part) >= cfg.min_points:
                    for piece in _cut_long_pass(idx[part], point_times, cfg.max_span_s, cfg.min_points):
                        passes.append((int(labels[members[0]]), piece))
    return passes


def band_threshold(
    pts: SlicePoints, passes, stem_cfg: StemConfig, r_range, middle_m: float, rng: np.random.Generator
) -> float:
    """One inlier threshold for the cloud: its largest passes measure the noise, on the circles seen on
    30 % of their circumference or more (a pass sees one side of a stem)."""
    largest = sorted(passes, key=lambda p: len(p[1]), reverse=True)[:NOISE_GROUPS]
    arcs = ((pts.xyz_m[idx, :2], pts.height_above_ground_m[idx] - middle_m) for _, idx in largest)
    threshold, _ = noise_threshold(
        arcs,
        threshold_m=stem_cfg.ransac_threshold_m,
        iterations=stem_cfg.ransac_iterations,
        radius_range_m=r_range,
        bin_deg=stem_cfg.arc_bin_deg,
        min_points=stem_cfg.min_points,
        min_arc_fraction=0.3,
        rng=rng,
    )
    return threshold


@dataclass(frozen=True)
class BandFit:
    """What the circles of one band share: its stem-surface points ``pts`` and all its points ``band``
    (both with times; ``all_tree`` the x, y tree of ``band``, to look inside circles), the parameters,
    the band's middle height above ground (``middle_m``, where centres are reported), the height its
    observations' inliers must span, the cloud's inlier threshold, the RANSAC radii and generator (one
    for the band, drawn from in order)."""

    pts: SlicePoints
    band: SlicePoints
    all_tree: cKDTree
    cfg: ObservationConfig
    stem_cfg: StemConfig
    middle_m: float
    min_extent_m: float
    threshold_m: float
    r_range: tuple[float, float]
    rng: np.random.Generator

    @property
    def times(self) -> NDArray[np.float64]:
        """(n,) the times of the surface points."""
        t = self.pts.gps_time_s
        assert t is not None  # the band's, with times
        return t


def pass_circles(passes: list[Pass], ctx: BandFit) -> tuple[list[tuple], list[Pass]]:
    """Step 4: one circle per pass (a few, one after the other, when neighbours share a candidate).
    Returns the observations and the passes (or what is left of them) that gave no circle."""
    pts, cfg, hag = ctx.pts, ctx.cfg, ctx.pts.height_above_ground_m
    found: list[tuple] = []
    leftovers: list[Pass] = []
    for candidate, idx in passes:
        remaining = idx
        for _ in range(_MAX_CIRCLES_PER_PASS):
            if len(remaining) < cfg.min_points:
                break
            fit = fit_circle(
                pts.xyz_m[remaining, :2],
                threshold_m=ctx.threshold_m,
                iterations=ctx.stem_cfg.ransac_iterations,
                radius_range_m=ctx.r_range,
                height_m=hag[remaining] - ctx.middle_m,
                bin_deg=ctx.stem_cfg.arc_bin_deg,
                adaptive_threshold=False,
                rng=ctx.rng,
            )
            if (
                fit is None
                or not _passes_tests(fit, cfg, ctx.band, ctx.all_tree, ctx.times[remaining], ctx.middle_m)
                or np.ptp(hag[remaining][fit.inliers]) < ctx.min_extent_m
            ):
                leftovers.append((candidate, remaining))
                break
            remaining = _claim(found, candidate, remaining, fit, pts, hag, ctx.middle_m, False)
    return found, leftovers


def borrowed_radius_circles(
    found: list[tuple], leftovers: list[Pass], ctx: BandFit, trajectory: Trajectory | None, origin: NDArray[np.float64]
) -> None:
    """Step 5: passes that saw only a sliver of a stem (a few % of its circle) cannot fix a radius, but
    they still locate the stem: take the radius of the nearest observation (the same tree on a better
    pass, most likely) and fit the centre alone. The observations are added to ``found``."""
    if not (found and leftovers):
        return
    pts, cfg, hag = ctx.pts, ctx.cfg, ctx.pts.height_above_ground_m
    centres = np.array([f[3].centre_xy_m for f in found])
    radii = np.array([f[3].radius_m for f in found])
    kd = cKDTree(centres)
    for candidate, idx in leftovers:
        xy = pts.xyz_m[idx, :2]
        mean = xy.mean(axis=0)
        dist, j = kd.query(mean)
        if dist > radii[j] + cfg.prior_search_m:
            continue
        away = _away_from_sensor(mean, ctx.times[idx], trajectory, origin, centres[j])
        fit = _fit_known_radius(xy, mean + radii[j] * away, float(radii[j]), ctx.threshold_m, ctx.stem_cfg.arc_bin_deg)
        if (
            fit is not None
            and fit.inlier_fraction >= _PRIOR_MIN_INLIER_FRACTION
            and _passes_tests(fit, cfg, ctx.band, ctx.all_tree, ctx.times[idx], ctx.middle_m, check_shape=False)
            and np.ptp(hag[idx][fit.inliers]) >= ctx.min_extent_m
        ):
            _claim(found, candidate, idx, fit, pts, hag, ctx.middle_m, True)


def _cut_long_pass(
    idx: NDArray[np.int64], times: NDArray[np.float64], max_span_s: float, min_points: int
) -> list[NDArray[np.int64]]:
    """A pass cut into pieces of at most ``max_span_s`` (equal in time), none under ``min_points``:
    each piece is held by one pose, and the drift moves over seconds."""
    t = times[idx]
    span = float(t.max() - t.min())
    n = min(int(np.ceil(span / max_span_s - 1e-9)), len(idx) // min_points)
    if n <= 1:
        return [idx]
    piece = np.minimum(((t - t.min()) / span * n).astype(np.int64), n - 1)
    return [idx[piece == k] for k in range(n) if np.count_nonzero(piece == k) >= min_points]


def _claim(
    found: list,
    candidate: int,
    idx: NDArray[np.int64],
    fit: CircleFit,
    pts: SlicePoints,
    hag: NDArray[np.float64],
    middle_m: float,
    prior: bool,
) -> NDArray[np.int64]:
    """Record an observation owning the points near its circle; return the pass's other points.

    An observation keeps the points within 3 thresholds (the back-end may trim them again); the rest
    of the pass may be a neighbouring stem.
    """
    resid = (
        np.hypot(*(pts.xyz_m[idx, :2] - fit.centre_xy_m - np.outer(hag[idx] - middle_m, fit.tilt_xy)).T) - fit.radius_m
    )
    own = np.abs(resid) <= _OWN_FACTOR * fit.threshold_m
    found.append((candidate, idx[own], np.abs(resid[own]) <= fit.threshold_m, fit, prior))
    return idx[~own]


def _away_from_sensor(mean_xy, times, trajectory: Trajectory | None, origin, fallback_centre) -> NDArray[np.float64]:
    """Unit vector from the arc towards the stem centre: away from the scanner (or towards a known centre)."""
    if trajectory is not None:
        t = float(np.clip(np.median(times), *trajectory.span_s))
        sensor = trajectory.interpolate(np.array([t]))[0][0] + trajectory.origin_m - origin
        u = mean_xy - sensor[:2]
    else:
        u = fallback_centre - mean_xy
    norm = np.hypot(*u)
    return u / norm if norm > 0 else np.array([1.0, 0.0])


def _fit_known_radius(xy, centre0, radius_m: float, threshold_m: float, bin_deg: float) -> CircleFit | None:
    """Centre of a circle of known radius through a short arc (robust LM), as a CircleFit."""
    centre = np.asarray(centre0, dtype=np.float64)
    inliers = np.ones(len(xy), dtype=bool)
    for _ in range(3):
        centre, _, _ = fit_circle_geometric(
            xy[inliers], centre, radius_m, huber_m=HUBER_FACTOR * threshold_m, fix_radius=True
        )
        resid = np.hypot(*(xy - centre).T) - radius_m
        new = np.abs(resid) <= threshold_m
        if new.sum() < 3:
            return None
        if np.array_equal(new, inliers):
            break
        inliers = new
    rmse = float(np.sqrt(np.mean(resid[inliers] ** 2)))
    return CircleFit(
        centre,
        radius_m,
        rmse,
        inliers,
        arc_fraction(xy[inliers], centre, bin_deg),
        np.zeros(2),
        int(np.count_nonzero(resid < -threshold_m)),
        threshold_m,
    )


def _passes_tests(
    fit: CircleFit,
    cfg: ObservationConfig,
    all_pts: SlicePoints,
    all_tree: cKDTree,
    times: NDArray[np.float64],
    middle_m: float,
    check_shape: bool = True,
) -> bool:
    """Diameter, arc, RMSE, inliers, and few points of the *same pass* inside the circle.

    Points of other passes may well lie inside: under trajectory error they are the offset arc of
    the same tree. ``check_shape`` False skips the diameter and arc tests (borrowed radius).
    """
    d = 2 * fit.radius_m
    if check_shape and not (cfg.min_diameter_m <= d <= cfg.max_diameter_m and fit.arc_fraction >= cfg.min_arc_fraction):
        return False
    if not (fit.rmse_m <= cfg.max_rmse_m and fit.n_inliers >= cfg.min_points):
        return False
    t_in = times[fit.inliers]
    reach = fit.radius_m + float(np.hypot(*fit.tilt_xy)) * 0.5
    near = np.asarray(all_tree.query_ball_point(fit.centre_xy_m, reach), dtype=np.int64)
    all_times = all_pts.gps_time_s
    assert all_times is not None  # the band's, with times
    near = near[(all_times[near] >= t_in.min()) & (all_times[near] <= t_in.max())]
    if len(near) == 0:
        return True
    h = all_pts.height_above_ground_m[near] - middle_m
    inside = inside_circle(all_pts.xyz_m[near, :2], h, fit.centre_xy_m, fit.tilt_xy, fit.radius_m, fit.threshold_m)
    return int(np.count_nonzero(inside)) <= cfg.max_inside_fraction * fit.n_inliers
