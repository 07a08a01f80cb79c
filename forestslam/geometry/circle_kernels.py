"""The numba kernels of the circle fits (:mod:`.circles`): the Levenberg–Marquardt loop of
:func:`~forestslam.geometry.circles.fit_circle_geometric` and the scoring of RANSAC's hypotheses in
:func:`~forestslam.geometry.circles.fit_circle`.
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["STEP_TOLERANCE_M", "best_hypothesis", "lm_circle"]

STEP_TOLERANCE_M = 1e-9  # LM stops when a step moves the parameters less than this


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
def lm_circle(d0, h, p, tilted, huber, iterations, fix_radius):  # pragma: no cover - numba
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
        if not improved or np.sqrt(np.sum(step * step)) < STEP_TOLERANCE_M:
            break
    return p


@nb.njit(cache=True, nogil=True)
def best_hypothesis(d, triples, score_idx, lo, hi, threshold, inside_penalty):  # pragma: no cover - numba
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
