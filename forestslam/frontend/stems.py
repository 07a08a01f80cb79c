"""Stems: circles fitted to a horizontal slice of the stems (Kukko et al. 2017), with DBH at 1.3 m.

The steps, each a plain function:

1. :func:`stem_surface_mask` keeps the points whose surface normal is near-horizontal: bark seen by the
   scanner; foliage, shrubs and ground scatter their normals and lose most of their points here.
2. :func:`cluster_xy` groups the survivors in x, y with DBSCAN, on occupied 2 cm cells so that a
   dense cloud costs no more than a sparse one.
3. :func:`fit_circle` per cluster: an algebraic fit (Taubin) of minimal samples inside RANSAC finds the
   consensus, then a geometric Levenberg–Marquardt fit refines centre and radius on the inliers
   (:func:`fit_circle_geometric`), optionally with a leaning axis.
4. :func:`fit_stems` keeps the circles with diameter ≥ ``min_diameter_m`` and arc coverage ≥
   ``min_arc_fraction`` (:func:`arc_fraction`), few outliers and a small residual, and measures DBH
   on the 1.0–1.6 m slice with the centre at 1.3 m above the ground at the stem.
5. Optionally, the taller stem as evidence (``fit_stems(..., column=...)``, the points 1.0–4.0 m above
   ground): the column is cut into 0.5 m layers, circles fitted in each are linked up the stem, and
   where such a chain shows a stem the breast-height slice did not give, one leaning, tapering
   cylinder (:func:`fit_tapered_axis`) is fitted to the column points near it, refitted on its points
   up to 2.5 m where they suffice (nearer breast height: the axis sweeps and the taper curves), and the
   stem reported at 1.3 m, flagged ``FROM_COLUMN``. The evidence it needs: a circular (small
   residual), opaque (few points inside) surface seen in at least three layers (≥ 1.5 m of stem) with
   ≥ ``min_arc_fraction`` of the circle covered; shrubs, foliage and branches give none of these together.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numba as nb
import numpy as np
from numpy.typing import NDArray

from ..config import SliceConfig, StemConfig
from .ground import GroundModel, SlicePoints

__all__ = [
    "CircleFit",
    "FEW_POINTS",
    "FROM_COLUMN",
    "HIGH_RMSE",
    "PARTIAL_ARC",
    "PASSES_DISAGREE",
    "QUALITY_FLAGS",
    "RADIUS_PRIOR",
    "StemFits",
    "arc_fraction",
    "cluster_xy",
    "fit_circle",
    "fit_circle_algebraic",
    "fit_circle_geometric",
    "fit_stems",
    "fit_tapered_axis",
    "stem_surface_mask",
]

logger = logging.getLogger(__name__)

Points2 = NDArray[np.float64]  # (n, 2) metres
Points3 = NDArray[np.float64]  # (n, 3) metres

# Quality bits of a stem (0: nothing to remark).
PARTIAL_ARC = 1        # under half of the circle seen
HIGH_RMSE = 2          # residual above half the allowed maximum
PASSES_DISAGREE = 4    # time-separated passes give centres apart: a double stem (trajectory error)
FEW_POINTS = 8         # fewer than twice the minimum of points
RADIUS_PRIOR = 16      # observations: arc too short to fit a radius; it comes from a nearby observation
FROM_COLUMN = 32       # stems: fitted on the 1.0–4.0 m column (leaning, tapering), not on the breast-height slice
QUALITY_FLAGS = {PARTIAL_ARC: "partial_arc", HIGH_RMSE: "high_rmse", PASSES_DISAGREE: "passes_disagree",
                 FEW_POINTS: "few_points", RADIUS_PRIOR: "radius_prior", FROM_COLUMN: "from_column"}

_CLUSTER_CELL_M = 0.02   # DBSCAN runs on occupied cells of this size (weighted by their point counts)
_RANSAC_SCORE_POINTS = 1500  # hypotheses are scored on at most this many points of a cluster
_HUBER_FACTOR = 0.5      # geometric fit: residuals beyond this fraction of the inlier threshold get Huber weights
_DISAGREE_M = 0.05       # passes whose centres lie farther apart than this (and 3 RMSE) disagree
_STEP_TOLERANCE_M = 1e-9  # LM stops when a step moves the parameters less than this
_INSIDE_PENALTY = 3.0    # RANSAC cost of a point inside the circle, in units of threshold²
_MAX_TILT = 0.35         # tan(19°): fitted leans beyond this are noise, the circle is refitted upright
_NOISE_FACTOR = 2.5      # adaptive inlier threshold: this many robust sigmas of the residuals ...
_MAX_THRESHOLD_FACTOR = 3.0  # ... between the configured threshold and this multiple of it
_NOISE_CLUSTERS = 40     # the largest clusters measure the cloud's noise
_MAX_STEMS_PER_CLUSTER = 3  # circles tried per cluster, one after the other
# The column (fit_stems(..., column=...)): circles per layer, linked up the stem, one tapered fit.
_LAYER_M = 0.5           # the column is cut into layers of this height above the ground
_LAYER_MIN_POINTS = 10   # fewest inliers of a layer circle
_LAYER_MIN_ARC = 0.15    # smallest arc of a layer circle (the whole stem must still cover min_arc_fraction)
_LINK_M = 0.03           # layer circles are one stem when their centres lie this close, plus _MAX_TILT per metre apart
_MIN_LAYERS = 3          # a column stem has >= _LAYER_SUPPORT inliers in this many layers (>= 1.5 m of stem)
_LAYER_SUPPORT = 5
_CIRCULAR_RMSE = 0.5     # a column circle's RMSE is at most this fraction of the inlier threshold: a circle
                         # through the arcs of two neighbouring stems, or a shrub's edge, fits worse
_TAPER_RANGE = (-0.10, 0.03)  # radius change per metre of height a stem may show, per metre of its radius
_TAPER_SLACK = 0.002     # ... give or take this many metres per metre (noise)
_CHAIN_AGREE = 0.25      # the cylinder's radius lies within this fraction (or 2 cm) of its layer circles'
_MEASURE_TOP_M = 2.5     # a column stem is measured on its points up to this height above ground when they
                         # span >= _MEASURE_SPAN_M: the axis sweeps and the taper curves, nearer 1.3 m is better
_MEASURE_SPAN_M = 1.0
_COLUMN_CELL_M = 0.01    # the column is thinned to its first point in each cell of this size (x, y, z)
_SAME_STEM_M = 0.05      # a column stem this close to another stem's surface (centres < r1 + r2 + this) is that stem


# --- circles ------------------------------------------------------------------------------------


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


def fit_circle_geometric(xy_m: Points2, centre_xy_m: NDArray[np.float64], radius_m: float,
                         height_m: NDArray[np.float64] | None = None, huber_m: float | None = None,
                         iterations: int = 30, fix_radius: bool = False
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
    p = _lm_circle(np.ascontiguousarray(d0), np.ascontiguousarray(h), p, tilted,
                   -1.0 if huber_m is None else float(huber_m), int(iterations), bool(fix_radius))
    tilt = p[3:5].copy() if tilted else np.zeros(2)
    return p[:2] + mean, float(abs(p[2])), tilt


# The LM loop in numba: thousands of fits of a few hundred points each, where numpy's per-call
# overhead cost more than the arithmetic (40 % of fit_stems before).
@nb.njit(cache=True, nogil=True)
def _lm_residuals(d0, h, q, tilted, huber, res, ux, uy, w):  # pragma: no cover - numba
    """Residuals, unit directions and Huber weights (1 without ``huber`` > 0) at q; returns the cost."""
    cost = 0.0
    for i in range(d0.shape[0]):
        cx, cy = q[0], q[1]
        if tilted:
            cx += h[i] * q[3]
            cy += h[i] * q[4]
        dx, dy = d0[i, 0] - cx, d0[i, 1] - cy
        rho = max(np.hypot(dx, dy), 1e-12)
        r = rho - q[2]
        a = abs(r)
        wi = 1.0 if huber <= 0.0 or a <= huber else huber / max(a, 1e-15)
        res[i], ux[i], uy[i], w[i] = r, dx / rho, dy / rho, wi
        cost += wi * r * r
    return cost


@nb.njit(cache=True, nogil=True)
def _solve_small(a, b):  # pragma: no cover - numba
    """x with a·x = b by Gaussian elimination with partial pivoting (a, b copied); ok False if singular."""
    k = b.shape[0]
    m = a.copy()
    x = b.copy()
    for c in range(k):
        piv = c
        for r in range(c + 1, k):
            if abs(m[r, c]) > abs(m[piv, c]):
                piv = r
        if m[piv, c] == 0.0:
            return x, False
        if piv != c:
            for j in range(k):
                m[c, j], m[piv, j] = m[piv, j], m[c, j]
            x[c], x[piv] = x[piv], x[c]
        for r in range(c + 1, k):
            f = m[r, c] / m[c, c]
            for j in range(c, k):
                m[r, j] -= f * m[c, j]
            x[r] -= f * x[c]
    for c in range(k - 1, -1, -1):
        acc = x[c]
        for j in range(c + 1, k):
            acc -= m[c, j] * x[j]
        x[c] = acc / m[c, c]
    return x, True


@nb.njit(cache=True, nogil=True)
def _lm_circle(d0, h, p, tilted, huber, iterations, fix_radius):  # pragma: no cover - numba
    """Levenberg–Marquardt on the parameters p = (cx, cy, r[, tilt_x, tilt_y]) of centred points d0."""
    n, k = d0.shape[0], p.shape[0]
    res, ux, uy, w = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    res_q, ux_q, uy_q, w_q = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    p = p.copy()
    current = _lm_residuals(d0, h, p, tilted, huber, res, ux, uy, w)
    lam = 1e-3
    jrow = np.zeros(k)
    step = np.zeros(k)
    for _ in range(iterations):
        A = np.zeros((k, k))
        g = np.zeros(k)
        for i in range(n):
            jrow[0], jrow[1] = -ux[i], -uy[i]
            jrow[2] = 0.0 if fix_radius else -1.0
            if tilted:
                jrow[3], jrow[4] = -ux[i] * h[i], -uy[i] * h[i]
            for a in range(k):
                wa = w[i] * jrow[a]
                g[a] += wa * res[i]
                for b in range(k):
                    A[a, b] += wa * jrow[b]
        if fix_radius:
            A[2, 2] = 1.0  # the radius column is zero: pin it
        improved = False
        for _ in range(10):
            damped = A.copy()
            for a in range(k):
                damped[a, a] += lam * (A[a, a] + 1e-12)
            step, ok = _solve_small(damped, -g)
            if not ok:
                lam *= 10
                continue
            q = p + step
            cost_q = _lm_residuals(d0, h, q, tilted, huber, res_q, ux_q, uy_q, w_q)
            if cost_q <= current:
                p, current = q, cost_q
                res, res_q = res_q, res
                ux, ux_q = ux_q, ux
                uy, uy_q = uy_q, uy
                w, w_q = w_q, w
                lam = max(lam / 10, 1e-9)
                improved = True
                break
            lam *= 10
        if not improved or np.sqrt(np.sum(step * step)) < _STEP_TOLERANCE_M:
            break
    return p


def fit_tapered_axis(xy_m: Points2, height_m: NDArray[np.float64], centre_xy_m: NDArray[np.float64],
                     radius_m: float, tilt_xy: NDArray[np.float64] | None = None, taper: float = 0.0,
                     huber_m: float | None = None, iterations: int = 30
                     ) -> tuple[NDArray[np.float64], float, NDArray[np.float64], float]:
    """Geometric fit of a leaning, tapering stem: minimise Σ ρ(‖p_i − c − t·h_i‖ − (r + k·h_i)) by
    Levenberg–Marquardt (6 unknowns: centre c, radius r, tilt t, taper k).

    Parameters
    ----------
    xy_m : (n, 2) points.
    height_m : (n,) their heights relative to where centre and radius are wanted (e.g. h − 1.3 m); they
        must span some height, or tilt and taper are not determined.
    centre_xy_m, radius_m, tilt_xy, taper : starting cylinder (tilt zeros when None).
    huber_m : residuals beyond this get Huber weights; None: plain least squares.
    iterations : most LM iterations.

    Returns
    -------
    centre_xy_m : (2,) at height 0; radius_m : at height 0; tilt_xy : (2,) metres of centre shift per
    metre of height; taper : metres of radius change per metre of height (negative: narrowing upward).

    >>> h = np.repeat([-0.3, 0.5, 1.5, 2.5], 90)
    >>> a = np.radians(np.tile(np.arange(0, 180, 2.0), 4))
    >>> r = 0.12 - 0.01 * h
    >>> xy = np.column_stack([3 + 0.05 * h + r * np.cos(a), -2 - 0.02 * h + r * np.sin(a)])
    >>> c, r0, t, k = fit_tapered_axis(xy, h, np.array([3.02, -2.01]), 0.1)
    >>> np.round(c, 9).tolist(), round(r0, 9), np.round(t, 9).tolist(), round(k, 9)
    ([3.0, -2.0], 0.12, [0.05, -0.02], -0.01)
    """
    xy = np.asarray(xy_m, dtype=np.float64)
    h = np.asarray(height_m, dtype=np.float64)
    mean = xy.mean(axis=0)
    d = xy - mean  # centred: well conditioned in map coordinates
    t0 = np.zeros(2) if tilt_xy is None else np.asarray(tilt_xy, dtype=np.float64)
    p = np.concatenate([np.asarray(centre_xy_m, dtype=np.float64) - mean, [radius_m], t0, [taper]])

    def evaluate(q):
        dx = d - q[:2] - np.outer(h, q[3:5])
        rho = np.maximum(np.hypot(*dx.T), 1e-12)
        res = rho - (q[2] + q[5] * h)
        w = np.ones(len(res)) if huber_m is None else np.minimum(1.0, huber_m / np.maximum(np.abs(res), 1e-15))
        return res, dx / rho[:, None], w, float(np.sum(w * res * res))

    res, u, w, cost = evaluate(p)
    lam = 1e-3
    for _ in range(iterations):
        J = np.column_stack([-u, -np.ones(len(h)), -u * h[:, None], -h])
        A = J.T @ (w[:, None] * J)
        g = J.T @ (w * res)
        improved = False
        for _ in range(10):
            try:
                step = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), -g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            q = p + step
            res_q, u_q, w_q, cost_q = evaluate(q)
            if cost_q <= cost:
                p, res, u, w, cost = q, res_q, u_q, w_q, cost_q
                lam = max(lam / 10, 1e-9)
                improved = True
                break
            lam *= 10
        if not improved or np.sqrt(np.sum(step * step)) < _STEP_TOLERANCE_M:
            break
    return p[:2] + mean, float(p[2]), p[3:5].copy(), float(p[5])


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


@nb.njit(cache=True, nogil=True)
def _best_hypothesis(d, triples, score_idx, lo, hi, threshold, inside_penalty):  # pragma: no cover - numba
    """(k, centre, radius) of the triple whose circumcircle (radius in [lo, hi]) has the least MSAC cost
    on the points ``score_idx`` (k = −1: none in range). A hypothesis stops being scored once its
    partial cost reaches the best so far: costs are non-negative, so it could not win (the first of
    equal costs wins, as with argmin)."""
    best, best_cost = -1, np.inf
    centre = np.zeros(2)
    radius = 0.0
    inside_cost = inside_penalty * threshold * threshold
    for k in range(triples.shape[0]):
        ax, ay = d[triples[k, 0], 0], d[triples[k, 0], 1]
        bx, by = d[triples[k, 1], 0], d[triples[k, 1], 1]
        cx, cy = d[triples[k, 2], 0], d[triples[k, 2], 1]
        den = 2.0 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
        if den == 0.0:
            continue  # collinear: no circle
        a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
        ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / den
        uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / den
        r = np.hypot(ax - ux, ay - uy)
        if not (r >= lo and r <= hi):  # also drops NaN
            continue
        cost = 0.0
        for m in score_idx:
            ex, ey = d[m, 0] - ux, d[m, 1] - uy
            e = np.sqrt(ex * ex + ey * ey) - r  # not hypot: 3x slower, and no overflow to guard against here
            cost += inside_cost if e < -threshold else min(abs(e), threshold) ** 2
            if cost >= best_cost:
                break
        if cost < best_cost:
            best, best_cost, radius = k, cost, r
            centre[0], centre[1] = ux, uy
    return best, centre, radius


def fit_circle(xy_m: Points2, *, threshold_m: float = 0.02, iterations: int = 200,
               radius_range_m: tuple[float, float] = (0.01, 1.0), height_m: NDArray[np.float64] | None = None,
               bin_deg: float = 20.0, adaptive_threshold: bool = True,
               rng: np.random.Generator | None = None) -> CircleFit | None:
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
    score_idx = rng.choice(n, _RANSAC_SCORE_POINTS, replace=False) if n > _RANSAC_SCORE_POINTS else np.arange(n)
    triples = rng.integers(0, n, size=(iterations, 3))
    # MSAC cost; points inside the circle cost more than other outliers: a stem is opaque, so a
    # circle drawn through a blob of foliage or shrub returns (points on both sides) scores badly.
    best, centre, radius = _best_hypothesis(d, triples, score_idx, lo, hi, threshold_m, _INSIDE_PENALTY)
    if best < 0:  # no circumcircle within the radius range
        if n <= 5:
            return None
        centre, radius = fit_circle_algebraic(d)
        if not (np.all(np.isfinite(centre)) and lo <= radius <= hi):
            return None
    # 2. Algebraic fit on the consensus, then geometric refinement; inliers re-chosen each round,
    #    with the threshold following the measured noise (bark and scanners differ: 5 mm to 3 cm).
    tilt = np.zeros(2)
    h = None if height_m is None else np.asarray(height_m, dtype=np.float64)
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
            d[inliers], centre, radius, height_m=h[inliers] if use_tilt else None, huber_m=_HUBER_FACTOR * thr)
        if np.hypot(*tilt) > _MAX_TILT:  # a lean beyond any stem's: the tilt fitted noise
            centre, radius, tilt = fit_circle_geometric(d[inliers], centre, radius, huber_m=_HUBER_FACTOR * thr)
        resid = np.hypot(*(d - centre - np.outer(h if h is not None else np.zeros(n), tilt)).T) - radius
        if adaptive_threshold:
            near = np.abs(resid) <= _MAX_THRESHOLD_FACTOR * threshold_m
            if near.sum() >= 3:
                sigma = 1.4826 * np.median(np.abs(resid[near]))
                thr = float(np.clip(_NOISE_FACTOR * sigma, threshold_m, _MAX_THRESHOLD_FACTOR * threshold_m))
        new = np.abs(resid) <= thr
        if np.array_equal(new, inliers):
            break
        inliers = new
    if inliers.sum() < 3:
        return None
    shift = np.outer(h if h is not None else np.zeros(n), tilt)
    resid = np.hypot(*(d - centre - shift).T) - radius
    rmse = float(np.sqrt(np.mean(resid[inliers] ** 2)))
    # Arc coverage around the centre at each point's own height.
    arc = arc_fraction((d - shift)[inliers], centre, bin_deg)
    n_inside = int(np.count_nonzero(resid < -thr))
    return CircleFit(centre + mean, radius, rmse, inliers, arc, tilt, n_inside, thr)


# --- stem points --------------------------------------------------------------------------------


def stem_surface_mask(xyz_m: Points3, neighbours: int = 16, max_normal_z: float = 0.5) -> NDArray[np.bool_]:
    """(n,) True for points whose surface normal is near-horizontal (|n_z| ≤ ``max_normal_z``).

    Normals come from the ``neighbours`` nearest points (open3d, PCA). Stem bark is a near-vertical
    surface; ground, branch tops and scattered foliage or shrub returns mostly are not.
    """
    xyz = np.asarray(xyz_m, dtype=np.float64)
    if len(xyz) <= neighbours:
        return np.ones(len(xyz), dtype=bool)
    import open3d as o3d  # heavy: imported only where normals are needed

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz - xyz.mean(axis=0)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(int(neighbours)))
    return np.abs(np.asarray(pcd.normals)[:, 2]) <= max_normal_z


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


# --- stems --------------------------------------------------------------------------------------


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
    quality : (n,) uint8 bit flags, 0 = nothing to remark; bits in :data:`QUALITY_FLAGS`.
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
        return {"id": self.id, "x": self.x_m, "y": self.y_m, "z": self.z_m, "dbh": self.dbh_m,
                "radius": self.radius_m, "n_points": self.n_points, "arc_fraction": self.arc_fraction,
                "rmse": self.rmse_m, "t_start": self.t_start_s, "t_end": self.t_end_s, "quality": self.quality}

    @staticmethod
    def empty(origin_m=None) -> "StemFits":
        f, i = np.empty(0), np.empty(0, np.int64)
        return StemFits(i, f, f, f, f, f, i, f, f, f, f, np.empty(0, np.uint8),
                        np.zeros(3) if origin_m is None else np.asarray(origin_m, dtype=np.float64))


def fit_stems(dbh_slice: SlicePoints, model: GroundModel, cfg: StemConfig | None = None,
              slices: SliceConfig | None = None, origin_m=None, gap_s: float = 1.0,
              surface_mask: NDArray[np.bool_] | None = None, column: SlicePoints | None = None,
              column_surface_mask: NDArray[np.bool_] | None = None) -> StemFits:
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
    surface_mask : (n,) the slice's stem-surface points (:func:`stem_surface_mask`) when already known,
        e.g. from the same slice before a trajectory correction moved it: normals are local to a pass,
        and a pass moves rigidly.
    column : optional points of the taller stem, about 1.0–4.0 m above ground (with gps_time and
        heights above ground, as :func:`~forestslam.frontend.ground.extract_slice` gives them). Where the
        column shows a stem that the breast-height slice did not give (too few points there, too
        short an arc, neighbours merged), the stem is fitted on the column with a leaning axis and a
        linear taper and reported at 1.3 m, flagged ``FROM_COLUMN`` (see the module's step 5); its
        ``n_points``, ``arc_fraction`` and ``rmse_m`` are those of the whole column's fit, its centre and
        DBH come from the fit's inliers up to 2.5 m. None: the breast-height slice alone, exactly as
        without this argument.
    column_surface_mask : (len(column),) the column's stem-surface points when already known.

    Returns
    -------
    StemFits
        Stems whose circle passes every test: diameter in [min, max], arc ≥ ``min_arc_fraction``,
        points inside the circle ≤ ``max_inside_fraction`` of the inliers, RMSE ≤ ``max_rmse_m``, ≥ ``min_points`` inliers.
        Stems from the column follow those found in the breast-height slice (whose ids are as without it).
    """
    cfg = cfg if cfg is not None else StemConfig()
    slices = slices if slices is not None else SliceConfig()
    origin = np.zeros(3) if origin_m is None else np.asarray(origin_m, dtype=np.float64)
    if len(dbh_slice) < cfg.min_points and (column is None or len(column) < cfg.min_points):
        return StemFits.empty(origin)
    # 1. Stem surface only, 2. clusters in x, y.
    surface = (stem_surface_mask(dbh_slice.xyz_m, cfg.normal_neighbours, cfg.max_normal_z)
               if surface_mask is None else np.asarray(surface_mask, dtype=bool))
    if len(surface) != len(dbh_slice):
        raise ValueError(f"surface_mask has {len(surface)} entries for a slice of {len(dbh_slice)} points")
    pts = dbh_slice.subset(surface)
    # Every slice point, filtered or not, counts when looking inside a circle: shrubs and foliage
    # put returns inside the circles drawn through their edges, opaque stems do not.
    from scipy.spatial import cKDTree

    all_xy = cKDTree(dbh_slice.xyz_m[:, :2])
    labels = cluster_xy(pts.xyz_m[:, :2], cfg.cluster_eps_m, cfg.cluster_min_samples)
    order = np.argsort(labels, kind="stable")
    bounds = np.flatnonzero(np.diff(labels[order])) + 1
    clusters = [m for m in np.split(order, bounds) if len(m) and labels[m[0]] >= 0]
    rows: list[tuple] = []
    rng = np.random.default_rng(0)
    radius_range = (cfg.min_diameter_m / 4, cfg.max_diameter_m / 2 * 1.5)
    # 3. The cloud's noise sets one inlier threshold for all its stems: adapted per cluster, a
    #    threshold would also widen for shrubs and let them pass as rough stems.
    threshold_m = _cloud_threshold(pts, clusters, cfg, slices, radius_range, rng)
    rejected = {"points": 0, "fit": 0, "tests": 0}
    for members in clusters:
        # Clusters may hold more than one stem (neighbours closer than eps): fit circles one after
        # the other, each on the points the previous ones did not explain.
        remaining = members
        for _ in range(_MAX_STEMS_PER_CLUSTER):
            if len(remaining) < cfg.min_points:
                rejected["points"] += 1
                break
            row, used = _fit_one_stem(pts.subset(remaining), model, cfg, slices, radius_range, rng,
                                      all_xy, dbh_slice.xyz_m[:, 2], threshold_m, gap_s)
            if row is None:
                rejected["fit"] += 1
                break
            if row == "rejected":
                rejected["tests"] += 1
                break
            rows.append(row)
            remaining = remaining[~used]
    logger.info("stems: %d kept; clusters rejected: %d too small, %d without a circle, %d failing the tests",
                len(rows), rejected["points"], rejected["fit"], rejected["tests"])
    # 5. The taller stem as evidence where the breast-height slice gave no stem: on the column points
    #    off the stems already found (their axes carried up their leans), thinned to one point per 1 cm
    #    cell (a spinning scanner close by puts millions of points there).
    if column is not None:
        if column_surface_mask is not None and len(column_surface_mask) != len(column):
            raise ValueError(f"column_surface_mask has {len(column_surface_mask)} entries for a column of "
                             f"{len(column)} points")
        free = np.flatnonzero(~_on_known_stems(column, rows, 2 * threshold_m))
        free = free[_thin(column.xyz_m[free], _COLUMN_CELL_M)]
        rest = column.subset(free)
        col_surface = (stem_surface_mask(rest.xyz_m, cfg.normal_neighbours, cfg.max_normal_z)
                       if column_surface_mask is None else np.asarray(column_surface_mask, dtype=bool)[free])
        rows += _column_stems(rest, col_surface, model, cfg, slices, radius_range, rng, threshold_m, gap_s, rows)
    if not rows:
        return StemFits.empty(origin)
    cols = list(zip(*rows))
    return StemFits(
        id=np.arange(1, len(rows) + 1, dtype=np.int64),
        x_m=np.array(cols[0]), y_m=np.array(cols[1]), z_m=np.array(cols[2]),
        radius_m=np.array(cols[3]), dbh_m=2 * np.array(cols[3]),
        n_points=np.array(cols[4], dtype=np.int64), arc_fraction=np.array(cols[5]),
        rmse_m=np.array(cols[6]), t_start_s=np.array(cols[7]), t_end_s=np.array(cols[8]),
        quality=np.array(cols[9], dtype=np.uint8), origin_m=origin)


def _cloud_threshold(pts: SlicePoints, clusters: list[NDArray[np.int64]], cfg: StemConfig, slices: SliceConfig,
                     radius_range: tuple[float, float], rng: np.random.Generator) -> float:
    """The inlier threshold for this cloud: the median adapted threshold of the largest stem-like clusters."""
    largest = sorted(clusters, key=len, reverse=True)[:_NOISE_CLUSTERS]
    found = []
    for members in largest:
        hag = pts.height_above_ground_m[members]
        sel = members[(hag >= slices.dbh_min_m) & (hag < slices.dbh_max_m)]
        if len(sel) < cfg.min_points:
            continue
        fit = fit_circle(pts.xyz_m[sel, :2], threshold_m=cfg.ransac_threshold_m,
                         iterations=cfg.ransac_iterations, radius_range_m=radius_range,
                         height_m=pts.height_above_ground_m[sel] - 1.3, bin_deg=cfg.arc_bin_deg,
                         adaptive_threshold=True, rng=rng)
        if (fit is not None and fit.arc_fraction >= 0.5 and fit.n_inliers >= cfg.min_points
                and cfg.min_diameter_m <= 2 * fit.radius_m <= cfg.max_diameter_m):
            found.append(fit.threshold_m)
    threshold = float(np.median(found)) if found else cfg.ransac_threshold_m
    logger.info("stem inlier threshold %.1f mm from %d clusters (configured minimum %.1f mm)",
                1000 * threshold, len(found), 1000 * cfg.ransac_threshold_m)
    return threshold


def _fit_one_stem(pts: SlicePoints, model: GroundModel, cfg: StemConfig, slices: SliceConfig,
                  radius_range: tuple[float, float], rng: np.random.Generator, all_xy, all_z,
                  threshold_m: float, gap_s: float):
    """One cluster → (row, used) with row = (x, y, z, r, n, arc, rmse, t0, t1, quality, tilt), None (no
    circle) or "rejected"; ``used`` (n,) marks the points the circle explains (inliers and inside)."""
    used = np.zeros(len(pts), dtype=bool)
    fit_args = dict(threshold_m=threshold_m, iterations=cfg.ransac_iterations, radius_range_m=radius_range,
                    bin_deg=cfg.arc_bin_deg, adaptive_threshold=False, rng=rng)
    # First circle on the band above the ground below each point, only to locate the stem.
    hag = pts.height_above_ground_m
    sel = np.flatnonzero((hag >= slices.dbh_min_m) & (hag < slices.dbh_max_m))
    if len(sel) < cfg.min_points:
        return None, used
    first = fit_circle(pts.xyz_m[sel, :2], height_m=hag[sel] - 1.3, **fit_args)
    if first is None:
        return None, used
    # Then heights above the ground *at the stem*, not below each point: on a slope the ground under
    # the uphill and downhill sides of a thick stem differs by decimetres.
    ground_z = float(model.height_at(np.array(first.centre_xy_m[0]), np.array(first.centre_xy_m[1])))
    h_all = pts.xyz_m[:, 2] - ground_z
    band = np.flatnonzero((h_all >= slices.dbh_min_m) & (h_all < slices.dbh_max_m))
    if len(band) < cfg.min_points:
        return None, used
    xy, h = pts.xyz_m[band, :2], h_all[band]
    fit = fit_circle(xy, height_m=h - 1.3, **fit_args)
    if fit is None:
        return None, used
    resid = np.hypot(*(pts.xyz_m[:, :2] - fit.centre_xy_m - np.outer(h_all - 1.3, fit.tilt_xy)).T) - fit.radius_m
    used = resid <= fit.threshold_m
    d = 2 * fit.radius_m
    # Points inside the circle, at each point's own height (the axis may lean).
    tilt_reach = float(np.hypot(*fit.tilt_xy)) * max(slices.dbh_max_m - 1.3, 1.3 - slices.dbh_min_m)
    near = np.asarray(all_xy.query_ball_point(fit.centre_xy_m, fit.radius_m + tilt_reach), dtype=np.int64)
    near_h = all_z[near] - ground_z
    near = near[(near_h >= slices.dbh_min_m) & (near_h < slices.dbh_max_m)]
    near_h = all_z[near] - ground_z
    near_r = np.hypot(*(all_xy.data[near] - fit.centre_xy_m - np.outer(near_h - 1.3, fit.tilt_xy)).T)
    n_inside = int(np.count_nonzero(near_r < fit.radius_m - fit.threshold_m))
    if not (cfg.min_diameter_m <= d <= cfg.max_diameter_m and fit.arc_fraction >= cfg.min_arc_fraction
            and n_inside <= cfg.max_inside_fraction * fit.n_inliers and fit.rmse_m <= cfg.max_rmse_m
            and fit.n_inliers >= cfg.min_points):
        return "rejected", used
    quality = 0
    if fit.arc_fraction < 0.5:
        quality |= PARTIAL_ARC
    if fit.rmse_m > 0.5 * cfg.max_rmse_m:
        quality |= HIGH_RMSE
    if fit.n_inliers < 2 * cfg.min_points:
        quality |= FEW_POINTS
    t0 = t1 = np.nan
    if pts.gps_time_s is not None:
        times = pts.gps_time_s[band]
        t_in = times[fit.inliers]
        t0, t1 = float(t_in.min()), float(t_in.max())
        if _passes_disagree(xy, times, fit, cfg, rng, gap_s):
            quality |= PASSES_DISAGREE
    row = (float(fit.centre_xy_m[0]), float(fit.centre_xy_m[1]), ground_z + 1.3, fit.radius_m,
           fit.n_inliers, fit.arc_fraction, fit.rmse_m, t0, t1, quality, fit.tilt_xy)
    return row, used


def _passes_disagree(xy: Points2, times: NDArray[np.float64], fit: CircleFit, cfg: StemConfig,
                     rng: np.random.Generator, gap_s: float) -> bool:
    """Whether passes (point runs split at time gaps) of one stem give circles apart from each other."""
    order = np.argsort(times)
    cut = np.flatnonzero(np.diff(times[order]) > gap_s) + 1
    if len(cut) == 0:
        return False
    centres = []
    for part in np.split(order, cut):
        if len(part) < cfg.min_points:
            continue
        f = fit_circle(xy[part], threshold_m=fit.threshold_m, iterations=cfg.ransac_iterations // 2,
                       radius_range_m=(fit.radius_m * 0.7, fit.radius_m * 1.3), bin_deg=cfg.arc_bin_deg,
                       adaptive_threshold=False, rng=rng)
        if f is not None and f.inside_fraction <= cfg.max_inside_fraction and f.n_inliers >= cfg.min_points:
            centres.append(f.centre_xy_m)
    if len(centres) < 2:
        return False
    c = np.asarray(centres)
    spread = np.max(np.hypot(*(c[:, None, :] - c[None, :, :]).transpose(2, 0, 1)))
    return bool(spread > max(_DISAGREE_M, 3 * fit.rmse_m))


# --- stems from the column ----------------------------------------------------------------------


def _column_stems(column: SlicePoints, surface: NDArray[np.bool_], model: GroundModel, cfg: StemConfig,
                  slices: SliceConfig, radius_range: tuple[float, float], rng: np.random.Generator,
                  threshold_m: float, gap_s: float, known_rows: list[tuple]) -> list[tuple]:
    """Rows (as :func:`_fit_one_stem`'s) of the stems the column shows and ``known_rows`` lack; ``column``
    holds the points off the known stems, ``surface`` marks its stem-surface points."""
    from scipy.spatial import cKDTree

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
        row = _fit_column_stem(pts, column, surface_xy, all_xy, model, cfg, slices, centre, tilt, radius, chain_h,
                               threshold_m, rng, gap_s)
        if row is None or _near_known(np.array(row[:2]), row[3], known_xy, known_r):
            rejected["tests"] += 1
            continue
        rows.append(row)
        known_xy.append(np.array(row[:2]))
        known_r.append(row[3])
    logger.info("column: %d layer circles, %d chains; %d stems added, %d already found, %d failing the tests",
                len(circles), len(chains), len(rows), rejected["known"], rejected["tests"])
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
        grid[i, j, :len(v)] = v
    ij = np.floor((pts.xyz_m[:, :2] - origin) / cell).astype(np.int64)
    cand = grid[ij[:, 0], ij[:, 1]]
    for k in range(cand.shape[1]):
        idx = np.flatnonzero(cand[:, k] >= 0)
        s = cand[idx, k]
        hh = pts.xyz_m[idx, 2] - ground_z[s] - 1.3
        on[idx[np.hypot(*(pts.xyz_m[idx, :2] - centre[s] - tilt[s] * hh[:, None]).T) <= radius[s]]] = True
    return on


def _layer_circles(pts: SlicePoints, cfg: StemConfig, slices: SliceConfig, radius_range: tuple[float, float],
                   rng: np.random.Generator, threshold_m: float) -> list[tuple[int, NDArray[np.float64], float, int]]:
    """(layer, centre at the layer's middle, radius, inliers) of the circles in each layer of the column."""
    hag = pts.height_above_ground_m
    layer = np.floor((hag - slices.dbh_min_m) / _LAYER_M).astype(np.int64)
    fit_args = dict(threshold_m=threshold_m, iterations=cfg.ransac_iterations, radius_range_m=radius_range,
                    bin_deg=cfg.arc_bin_deg, adaptive_threshold=False, rng=rng)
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
                if fit is None or not (fit.n_inliers >= _LAYER_MIN_POINTS and fit.arc_fraction >= _LAYER_MIN_ARC
                                       and fit.rmse_m <= _CIRCULAR_RMSE * fit.threshold_m
                                       and fit.inside_fraction <= cfg.max_inside_fraction
                                       and cfg.min_diameter_m / 2 <= 2 * fit.radius_m <= cfg.max_diameter_m):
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
        gate = _LINK_M + _MAX_TILT * abs(target_layer - layer[i]) * _LAYER_M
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


def _chain_axis(circles: list[tuple[int, NDArray[np.float64], float, int]], base_m: float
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


def _fit_column_stem(pts: SlicePoints, column: SlicePoints, surface_xy, all_xy, model: GroundModel,
                     cfg: StemConfig, slices: SliceConfig, centre: NDArray[np.float64], tilt: NDArray[np.float64],
                     radius: float, chain_h: float, threshold_m: float, rng: np.random.Generator, gap_s: float):
    """One leaning, tapering cylinder fitted to the column's stem-surface points ``pts`` near an axis
    (centre at 1.3 m, tilt, radius at ``chain_h`` above 1.3 m: its layer circles') → a row as
    :func:`_fit_one_stem`'s, or None when a test fails."""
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
    taper, inliers = 0.0, None
    for _ in range(2):  # the ground at the stem, then the fit, twice: the centre moves the ground on a slope
        ground_z = float(model.height_at(np.array(centre[0]), np.array(centre[1])))
        h = z - ground_z - 1.3
        gate = max(2 * thr, thr + 0.02)  # generous first: the chain's axis is a few centimetres off
        for _ in range(6):
            resid = np.hypot(*(xy - centre - np.outer(h, tilt)).T) - (radius + taper * h)
            sel = np.abs(resid) <= gate
            if np.array_equal(sel, inliers) or sel.sum() < cfg.min_points:
                break
            inliers = sel
            centre, radius, tilt, taper = fit_tapered_axis(xy[sel], h[sel], centre, radius, tilt, taper,
                                                           huber_m=_HUBER_FACTOR * thr)
            if not (np.all(np.isfinite(centre)) and radius > 0 and np.hypot(*tilt) <= _MAX_TILT):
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
    rr = np.hypot(*(column.xyz_m[near, :2] - centre - np.outer(hh, tilt)).T)
    n_inside = int(np.count_nonzero(rr < radius + taper * hh - thr))
    logger.debug("column stem at (%.2f, %.2f): d %.3f m (layers %.3f), %d inliers in %d layers, arc %.2f, "
                 "rmse %.1f mm, %d inside, tilt %.3f, taper %.4f", centre[0], centre[1], 2 * radius,
                 2 * chain_radius, n_in, np.count_nonzero(counts >= _LAYER_SUPPORT), arc, 1000 * rmse, n_inside,
                 np.hypot(*tilt), taper)
    if not (np.count_nonzero(counts >= _LAYER_SUPPORT) >= _MIN_LAYERS
            and cfg.min_diameter_m <= 2 * radius <= cfg.max_diameter_m and arc >= cfg.min_arc_fraction
            and rmse <= min(cfg.max_rmse_m, _CIRCULAR_RMSE * thr) and n_inside <= cfg.max_inside_fraction * n_in
            and _TAPER_RANGE[0] * radius - _TAPER_SLACK <= taper <= _TAPER_RANGE[1] * radius + _TAPER_SLACK
            and abs(radius + taper * chain_h - chain_radius) <= max(0.02, _CHAIN_AGREE * chain_radius)):
        return None
    centre, radius, tilt, taper = _measure_low(xy, h, inl, centre, radius, tilt, taper, thr, cfg)
    quality = FROM_COLUMN
    if arc < 0.5:
        quality |= PARTIAL_ARC
    if rmse > 0.5 * cfg.max_rmse_m:
        quality |= HIGH_RMSE
    if n_in < 2 * cfg.min_points:
        quality |= FEW_POINTS
    t0 = t1 = np.nan
    if pts.gps_time_s is not None:
        times = pts.gps_time_s[cand][inl]
        t0, t1 = float(times.min()), float(times.max())
        # Passes compared at 1.3 m: each inlier carried along the axis and scaled to the radius there.
        q = centre + (xy[inl] - centre - np.outer(h_in, tilt)) * (radius / (radius + taper * h_in))[:, None]
        at_13 = CircleFit(centre, radius, rmse, np.ones(n_in, bool), arc, threshold_m=thr)
        if _passes_disagree(q, times, at_13, cfg, rng, gap_s):
            quality |= PASSES_DISAGREE
    return (float(centre[0]), float(centre[1]), ground_z + 1.3, float(radius), n_in, arc, rmse, t0, t1, quality,
            tilt)


def _measure_low(xy: Points2, h: NDArray[np.float64], inliers: NDArray[np.bool_], centre: NDArray[np.float64],
                 radius: float, tilt: NDArray[np.float64], taper: float, thr: float, cfg: StemConfig):
    """The cylinder refitted on its inliers up to ``_MEASURE_TOP_M`` above ground (heights ``h`` relative
    to 1.3 m) when they are enough and span ``_MEASURE_SPAN_M``; else the cylinder given."""
    top = _MEASURE_TOP_M - 1.3
    sel = inliers & (h <= top)
    if sel.sum() < cfg.min_points or np.ptp(h[sel]) < _MEASURE_SPAN_M:
        return centre, radius, tilt, taper
    c, r, t, k = centre, radius, tilt, taper
    for _ in range(4):
        c, r, t, k = fit_tapered_axis(xy[sel], h[sel], c, r, t, k, huber_m=_HUBER_FACTOR * thr)
        if not (np.all(np.isfinite(c)) and r > 0 and np.hypot(*t) <= _MAX_TILT):
            return centre, radius, tilt, taper
        new = (np.abs(np.hypot(*(xy - c - np.outer(h, t)).T) - (r + k * h)) <= thr) & (h <= top)
        if np.array_equal(new, sel) or new.sum() < cfg.min_points:
            break
        sel = new
    return c, r, t, k
