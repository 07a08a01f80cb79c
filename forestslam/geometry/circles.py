"""Circles fitted to points in x, y: stem cross-sections, upright or leaning.

:func:`fit_circle` is the robust fit: an algebraic fit (Taubin, :func:`fit_circle_algebraic`) of
minimal samples inside RANSAC finds the consensus, then a geometric Levenberg–Marquardt fit
(:func:`fit_circle_geometric`) refines centre and radius on the inliers, optionally with a leaning axis.
Around it: the arc a circle's points cover (:func:`arc_fraction`), the points inside a circle
(:func:`inside_circle`), the radii worth a hypothesis (:func:`radius_search_range`) and one inlier
threshold for a whole cloud from its noise (:func:`noise_threshold`). The loops that run thousands of
times per cloud (the LM iterations, the scoring of RANSAC's hypotheses) are numba kernels in
:mod:`.circle_kernels`.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .circle_kernels import best_hypothesis, lm_circle

__all__ = [
    "CircleFit",
    "HUBER_FACTOR",
    "MAX_TILT",
    "NOISE_GROUPS",
    "arc_fraction",
    "fit_circle",
    "fit_circle_algebraic",
    "fit_circle_geometric",
    "inside_circle",
    "noise_threshold",
    "radius_search_range",
]

Points2 = NDArray[np.float64]  # (n, 2) metres

_RANSAC_SCORE_POINTS = 1500  # hypotheses are scored on at most this many points of a cluster
HUBER_FACTOR = 0.5  # geometric fits: residuals beyond this fraction of the inlier threshold get Huber weights
_INSIDE_PENALTY = 3.0  # RANSAC cost of a point inside the circle, in units of threshold²
MAX_TILT = 0.35  # tan(19°): fitted leans beyond this are noise (a circle is refitted upright)
_NOISE_FACTOR = 2.5  # adaptive inlier threshold: this many robust sigmas of the residuals ...
_MAX_THRESHOLD_FACTOR = 3.0  # ... between the configured threshold and this multiple of it
NOISE_GROUPS = 40  # the largest point groups (clusters, passes) measure the cloud's noise


@dataclass(frozen=True)
class CircleFit:
    """A circle fitted to points in x, y.

    Attributes
    ----------
    centre_xy_m : (2,) centre, local metres (with a leaning axis: at height 0 of the heights given).
    radius_m : radius, metres.
    rmse_m : RMS distance of the inliers from the circle, metres.
    inliers : (n,) bool, the points within the inlier threshold.
    arc_fraction : fraction of the circle covered by the inliers, 0–1.
    tilt_xy : (2,) horizontal shift of the centre per metre of height (zeros without heights).
    n_inside : points farther than the threshold *inside* the circle (a stem is opaque: few expected).
    threshold_m : the inlier threshold finally used (adapted to the residual noise).
    """

    centre_xy_m: NDArray[np.float64]
    radius_m: float
    rmse_m: float
    inliers: NDArray[np.bool_]
    arc_fraction: float
    tilt_xy: NDArray[np.float64] = field(default_factory=lambda: np.zeros(2))
    n_inside: int = 0
    threshold_m: float = 0.0

    @property
    def inside_fraction(self) -> float:
        """Points inside the circle per inlier."""
        return self.n_inside / max(self.n_inliers, 1)

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))

    @property
    def inlier_fraction(self) -> float:
        return self.n_inliers / max(len(self.inliers), 1)


def fit_circle_algebraic(xy_m: Points2) -> tuple[NDArray[np.float64], float]:
    """Taubin's algebraic circle fit (SVD form, Chernov 2010): nearly unbiased on partial arcs.

    Parameters
    ----------
    xy_m : (n, 2) points, n ≥ 3.

    Returns
    -------
    centre_xy_m : (2,); radius_m : float. Collinear points give an infinite radius.

    >>> t = np.linspace(0, 1, 5)
    >>> c, r = fit_circle_algebraic(np.column_stack([2 + 0.5 * np.cos(t), -1 + 0.5 * np.sin(t)]))
    >>> np.round(c, 9).tolist(), round(r, 9)
    ([2.0, -1.0], 0.5)
    """
    xy = np.asarray(xy_m, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 3:
        raise ValueError(f"a circle fit needs (n >= 3, 2) points, got shape {xy.shape}")
    mean = xy.mean(axis=0)
    d = xy - mean
    z = np.einsum("ij,ij->i", d, d)
    z_mean = z.mean()
    if z_mean <= 0:
        return mean, 0.0
    scale = 2.0 * np.sqrt(z_mean)
    _, _, vt = np.linalg.svd(np.column_stack([(z - z_mean) / scale, d]), full_matrices=False)
    a = vt[2]
    a0 = a[0] / scale
    if abs(a0) < 1e-14:
        return np.full(2, np.inf), np.inf
    a3 = -z_mean * a0
    centre = -a[1:3] / (2.0 * a0) + mean
    radius = float(np.sqrt(max(a[1] ** 2 + a[2] ** 2 - 4.0 * a0 * a3, 0.0)) / (2.0 * abs(a0)))
    return centre, radius


def fit_circle_geometric(
    xy_m: Points2,
    centre_xy_m: NDArray[np.float64],
    radius_m: float,
    height_m: NDArray[np.float64] | None = None,
    huber_m: float | None = None,
    iterations: int = 30,
    fix_radius: bool = False,
) -> tuple[NDArray[np.float64], float, NDArray[np.float64]]:
    """Geometric circle fit: minimise Σ ρ(‖p_i − c(h_i)‖ − r) by Levenberg–Marquardt.

    Parameters
    ----------
    xy_m : (n, 2) points.
    centre_xy_m, radius_m : starting circle (e.g. from :func:`fit_circle_algebraic`).
    height_m : optional (n,) heights of the points; the centre then moves linearly with height,
        c(h) = c + tilt·h, which a leaning stem needs (5 unknowns instead of 3). The returned centre is
        the one at h = 0, so pass heights relative to where the centre is wanted (e.g. h − 1.3 m).
    huber_m : residuals beyond this get Huber weights (robust to the odd outlier); None: plain least squares.
    iterations : most LM iterations.
    fix_radius : keep ``radius_m`` and fit only the centre (a short arc with a radius known from
        elsewhere).

    Returns
    -------
    centre_xy_m : (2,); radius_m : float; tilt_xy : (2,) metres of centre shift per metre of height.
    """
    xy = np.asarray(xy_m, dtype=np.float64)
    mean = xy.mean(axis=0)
    d0 = xy - mean  # centred, so the normal equations stay well conditioned in map coordinates
    tilted = height_m is not None
    h = np.asarray(height_m, dtype=np.float64) if tilted else np.zeros(len(xy))
    p = np.concatenate([np.asarray(centre_xy_m, dtype=np.float64) - mean, [radius_m], np.zeros(2 if tilted else 0)])
    p = lm_circle(
        np.ascontiguousarray(d0),
        np.ascontiguousarray(h),
        p,
        tilted,
        -1.0 if huber_m is None else float(huber_m),
        int(iterations),
        bool(fix_radius),
    )
    tilt = p[3:5].copy() if tilted else np.zeros(2)
    return p[:2] + mean, float(abs(p[2])), tilt


def arc_fraction(xy_m: Points2, centre_xy_m: NDArray[np.float64], bin_deg: float = 10.0) -> float:
    """Fraction of the circle around ``centre_xy_m`` covered by the points, 0–1.

    Gaps between angularly consecutive points narrower than ``bin_deg`` count as covered, so an arc of
    dense points spanning 108° gives 0.30.

    >>> t = np.radians(np.arange(0.0, 108.01, 1.0))
    >>> round(arc_fraction(np.column_stack([np.cos(t), np.sin(t)]), np.zeros(2)), 3)
    0.3
    """
    xy = np.asarray(xy_m, dtype=np.float64)
    if len(xy) == 0:
        return 0.0
    ang = np.sort(np.arctan2(xy[:, 1] - centre_xy_m[1], xy[:, 0] - centre_xy_m[0]))
    gaps = np.diff(np.append(ang, ang[0] + 2 * np.pi))
    return float(np.clip(1.0 - gaps[gaps > np.radians(bin_deg)].sum() / (2 * np.pi), 0.0, 1.0))


def fit_circle(
    xy_m: Points2,
    *,
    threshold_m: float = 0.02,
    iterations: int = 200,
    radius_range_m: tuple[float, float] = (0.01, 1.0),
    height_m: NDArray[np.float64] | None = None,
    bin_deg: float = 20.0,
    adaptive_threshold: bool = True,
    rng: np.random.Generator | None = None,
) -> CircleFit | None:
    """Robust circle: RANSAC on minimal samples, then geometric refinement on the inliers.

    Parameters
    ----------
    xy_m : (n, 2) points, local metres.
    threshold_m : a point within this distance of the circle is an inlier (the smallest threshold
        when ``adaptive_threshold``).
    iterations : RANSAC hypotheses.
    radius_range_m : hypotheses with radii outside [lo, hi] are ignored (a straight line is a huge circle).
    height_m : optional (n,) heights for a leaning axis (see :func:`fit_circle_geometric`).
    bin_deg : angular bin of :func:`arc_fraction`.
    adaptive_threshold : re-set the inlier threshold to 2.5 robust sigmas of the residuals, between
        ``threshold_m`` and 3 × ``threshold_m``, so noisier scanners keep their stem points.
    rng : random generator; a fixed seed by default, so results repeat.

    Returns
    -------
    CircleFit, or None when fewer than 3 points or no hypothesis within the radius range.
    """
    xy = np.asarray(xy_m, dtype=np.float64)
    n = len(xy)
    if n < 3:
        return None
    rng = rng if rng is not None else np.random.default_rng(0)
    lo, hi = radius_range_m
    mean = xy.mean(axis=0)
    d = xy - mean
    # 1. RANSAC: circumcircles of random triples, scored (MSAC) on a subset of the points.
    start = _ransac_circle(d, threshold_m, iterations, lo, hi, rng)
    if start is None:
        return None
    # 2. Algebraic fit on the consensus, then geometric refinement; inliers re-chosen each round,
    #    with the threshold following the measured noise (bark and scanners differ: 5 mm to 3 cm).
    h = None if height_m is None else np.asarray(height_m, dtype=np.float64)
    refined = _refine_circle(d, h, *start, threshold_m, lo, hi, adaptive_threshold)
    if refined is None:
        return None
    centre, radius, tilt, inliers, thr = refined
    shift = np.outer(h if h is not None else np.zeros(n), tilt)
    resid = np.hypot(*(d - centre - shift).T) - radius
    rmse = float(np.sqrt(np.mean(resid[inliers] ** 2)))
    # Arc coverage around the centre at each point's own height.
    arc = arc_fraction((d - shift)[inliers], centre, bin_deg)
    n_inside = int(np.count_nonzero(resid < -thr))
    return CircleFit(centre + mean, radius, rmse, inliers, arc, tilt, n_inside, thr)


def _ransac_circle(
    d: Points2, threshold_m: float, iterations: int, lo: float, hi: float, rng: np.random.Generator
) -> tuple[NDArray[np.float64], float] | None:
    """Step 1 of :func:`fit_circle`: (centre, radius) of the best circumcircle of ``iterations`` random
    triples of the centred points ``d`` with its radius in [lo, hi]; without one, the algebraic fit of
    all the points (more than 5 of them) if its radius is in range; else None."""
    n = len(d)
    score_idx = rng.choice(n, _RANSAC_SCORE_POINTS, replace=False) if n > _RANSAC_SCORE_POINTS else np.arange(n)
    triples = rng.integers(0, n, size=(iterations, 3))
    # MSAC cost; points inside the circle cost more than other outliers: a stem is opaque, so a
    # circle drawn through a blob of foliage or shrub returns (points on both sides) scores badly.
    best, centre, radius = best_hypothesis(d, triples, score_idx, lo, hi, threshold_m, _INSIDE_PENALTY)
    if best < 0:  # no circumcircle within the radius range
        if n <= 5:
            return None
        centre, radius = fit_circle_algebraic(d)
        if not (np.all(np.isfinite(centre)) and lo <= radius <= hi):
            return None
    return centre, radius


def _refine_circle(
    d: Points2,
    h: NDArray[np.float64] | None,
    centre: NDArray[np.float64],
    radius: float,
    threshold_m: float,
    lo: float,
    hi: float,
    adaptive_threshold: bool,
) -> tuple[NDArray[np.float64], float, NDArray[np.float64], NDArray[np.bool_], float] | None:
    """Step 2 of :func:`fit_circle`: up to four rounds of an algebraic fit on the inliers, a geometric
    fit (leaning when the inliers span heights ``h``), and the inliers (and, ``adaptive_threshold``,
    the threshold) chosen again. Returns (centre, radius, tilt, inliers, threshold), or None when
    fewer than 3 inliers remain."""
    n = len(d)
    tilt = np.zeros(2)
    thr = threshold_m
    inliers = np.abs(np.hypot(*(d - centre).T) - radius) <= thr
    for _ in range(4):
        if inliers.sum() < 3:
            return None
        c_alg, r_alg = fit_circle_algebraic(d[inliers])
        if np.all(np.isfinite(c_alg)) and lo / 2 <= r_alg <= 2 * hi:
            centre, radius = c_alg, r_alg
        use_tilt = h is not None and inliers.sum() >= 8 and np.ptp(h[inliers]) > 0.1
        centre, radius, tilt = fit_circle_geometric(
            d[inliers],
            centre,
            radius,
            height_m=h[inliers] if use_tilt and h is not None else None,
            huber_m=HUBER_FACTOR * thr,
        )
        if np.hypot(*tilt) > MAX_TILT:  # a lean beyond any stem's: the tilt fitted noise
            centre, radius, tilt = fit_circle_geometric(d[inliers], centre, radius, huber_m=HUBER_FACTOR * thr)
        resid = np.hypot(*(d - centre - np.outer(h if h is not None else np.zeros(n), tilt)).T) - radius
        if adaptive_threshold:
            thr = _noise_adapted_threshold(resid, threshold_m, thr)
        new = np.abs(resid) <= thr
        if np.array_equal(new, inliers):
            break
        inliers = new
    if inliers.sum() < 3:
        return None
    return centre, radius, tilt, inliers, thr


def _noise_adapted_threshold(resid: NDArray[np.float64], threshold_m: float, thr: float) -> float:
    """The inlier threshold at 2.5 robust sigmas of the residuals near the circle, between ``threshold_m``
    and 3 × ``threshold_m``; ``thr`` (the current one) when fewer than 3 residuals are near."""
    near = np.abs(resid) <= _MAX_THRESHOLD_FACTOR * threshold_m
    if near.sum() >= 3:
        sigma = 1.4826 * np.median(np.abs(resid[near]))
        thr = float(np.clip(_NOISE_FACTOR * sigma, threshold_m, _MAX_THRESHOLD_FACTOR * threshold_m))
    return thr


def radius_search_range(min_diameter_m: float, max_diameter_m: float) -> tuple[float, float]:
    """The radii RANSAC tries for stems of diameters in [min, max]: wider than the diameter tests on
    both sides, which come after the refinement (a hypothesis from three noisy points is rough).

    >>> radius_search_range(0.1, 1.0)
    (0.025, 0.75)
    """
    return (min_diameter_m / 4, max_diameter_m / 2 * 1.5)


def inside_circle(
    xy_m: Points2,
    height_m: NDArray[np.float64],
    centre_xy_m: NDArray[np.float64],
    tilt_xy: NDArray[np.float64],
    radius_m: float,
    margin_m: float,
    taper: float = 0.0,
) -> NDArray[np.bool_]:
    """(n,) True for the points more than ``margin_m`` inside a circle, each at its own height.

    The circle's centre moves with height, c + tilt·h, and with ``taper`` its radius too, r + taper·h
    (``height_m`` relative to where ``centre_xy_m`` and ``radius_m`` hold). A stem is opaque: the
    scanner sees its bark, not its inside, so points inside are foliage or shrub around which a
    circle was drawn.

    >>> inside_circle(np.array([[0.05, 0.0], [0.3, 0.0]]), np.zeros(2), np.zeros(2), np.zeros(2), 0.2, 0.02).tolist()
    [True, False]
    """
    dist = np.hypot(*(xy_m - centre_xy_m - np.outer(height_m, tilt_xy)).T)
    return dist < (radius_m - margin_m if taper == 0.0 else radius_m + taper * height_m - margin_m)


def noise_threshold(
    arcs: Iterable[tuple[Points2, NDArray[np.float64]]],
    *,
    threshold_m: float,
    iterations: int,
    radius_range_m: tuple[float, float],
    bin_deg: float,
    min_points: int,
    min_arc_fraction: float,
    diameter_range_m: tuple[float, float] | None = None,
    rng: np.random.Generator,
) -> tuple[float, int]:
    """One inlier threshold for a cloud: the median adapted threshold (:func:`fit_circle`) of the stem-like
    circles among ``arcs``.

    Adapted per cluster, a threshold would also widen for shrubs and let them pass as rough stems; the
    cloud's largest stems measure its noise (bark and scanners differ: 5 mm to 3 cm) for all of them.

    Parameters
    ----------
    arcs : (xy, height) of the points of the largest groups (e.g. :data:`NOISE_GROUPS` of them), heights
        relative to where the centre is wanted; fitted in this order with ``rng``.
    threshold_m, iterations, radius_range_m, bin_deg : as for :func:`fit_circle` (``threshold_m`` is the
        smallest threshold, and the one returned when no circle is stem-like).
    min_points, min_arc_fraction, diameter_range_m : a circle is stem-like with this many inliers, this
        arc and (when given) its diameter in this range.

    Returns
    -------
    threshold_m : float; circles : how many stem-like circles measured it.
    """
    found = []
    for xy, h in arcs:
        fit = fit_circle(
            xy,
            threshold_m=threshold_m,
            iterations=iterations,
            radius_range_m=radius_range_m,
            height_m=h,
            bin_deg=bin_deg,
            adaptive_threshold=True,
            rng=rng,
        )
        if (
            fit is not None
            and fit.arc_fraction >= min_arc_fraction
            and fit.n_inliers >= min_points
            and (diameter_range_m is None or diameter_range_m[0] <= 2 * fit.radius_m <= diameter_range_m[1])
        ):
            found.append(fit.threshold_m)
    return (float(np.median(found)) if found else threshold_m), len(found)
