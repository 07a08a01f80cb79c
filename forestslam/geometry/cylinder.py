"""A leaning, tapering cylinder fitted to points: a stem over the metres of its column, where one circle
(:mod:`.circles`) holds only a slice of it."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .circle_kernels import STEP_TOLERANCE_M

__all__ = ["fit_tapered_axis"]

Points2 = NDArray[np.float64]  # (n, 2) metres


def fit_tapered_axis(
    xy_m: Points2,
    height_m: NDArray[np.float64],
    centre_xy_m: NDArray[np.float64],
    radius_m: float,
    tilt_xy: NDArray[np.float64] | None = None,
    taper: float = 0.0,
    huber_m: float | None = None,
    iterations: int = 30,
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

    state = _tapered_residuals(p, d, h, huber_m)
    lam = 1e-3
    for _ in range(iterations):
        p, state, lam, step = _damped_step(p, state, lam, d, h, huber_m)
        if step is None or np.sqrt(np.sum(step * step)) < STEP_TOLERANCE_M:
            break
    return p[:2] + mean, float(p[2]), p[3:5].copy(), float(p[5])


_State = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], float]  # res, u, w, cost


def _tapered_residuals(q: NDArray[np.float64], d: Points2, h: NDArray[np.float64], huber_m: float | None) -> _State:
    """At the parameters q = (c, r, t, k) of the centred points ``d``: the residuals ρ_i − (r + k·h_i),
    the unit directions from the axis, the Huber weights (ones without ``huber_m``) and the weighted cost."""
    dx = d - q[:2] - np.outer(h, q[3:5])
    rho = np.maximum(np.hypot(*dx.T), 1e-12)
    res = rho - (q[2] + q[5] * h)
    w = np.ones(len(res)) if huber_m is None else np.minimum(1.0, huber_m / np.maximum(np.abs(res), 1e-15))
    return res, dx / rho[:, None], w, float(np.sum(w * res * res))


def _damped_step(
    p: NDArray[np.float64], state: _State, lam: float, d: Points2, h: NDArray[np.float64], huber_m: float | None
) -> tuple[NDArray[np.float64], _State, float, NDArray[np.float64] | None]:
    """One Levenberg–Marquardt iteration from ``p`` (``state`` its residuals): the damping raised
    tenfold until a step lowers the cost, at most ten times. Returns the new parameters, their
    state, the damping and the step taken (None, and ``p`` unchanged, when no step lowered the cost)."""
    res, u, w, cost = state
    J = np.column_stack([-u, -np.ones(len(h)), -u * h[:, None], -h])
    A = J.T @ (w[:, None] * J)
    g = J.T @ (w * res)
    for _ in range(10):
        try:
            step = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), -g)
        except np.linalg.LinAlgError:
            lam *= 10
            continue
        q = p + step
        trial = _tapered_residuals(q, d, h, huber_m)
        if trial[3] <= cost:
            return q, trial, max(lam / 10, 1e-9), step
        lam *= 10
    return p, state, lam, None
