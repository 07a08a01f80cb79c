"""GNSS-IMU errors under canopy: what the navigation solution reports instead of the truth.

The error is smooth (a filtered solution), small on open road, and grows to decimetres under canopy:
each component is a unit-variance second-order Gauss–Markov process scaled by a canopy-dependent
sigma that degrades quickly when the canopy closes and reconverges slowly in the open. Optional
jumps model sudden fixes to a wrong ambiguity. The trajectory carries its own 1-σ estimates, which
follow the true envelope only loosely, as real ones do.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter
from scipy.signal import lfilter
from scipy.special import expit

from ..geometry.pose import Trajectory, rotation_from_rpy_deg
from .forest import Stand
from .scene import GnssSection, Scene

F64 = NDArray[np.float64]

CANOPY_CELL_M = 2.0


def canopy_cover(stand: Stand, xy_m: F64, bounds_m: tuple[float, float, float, float]) -> F64:
    """Fraction of sky hidden by crowns around each position, 0 (open) … 1 (closed canopy).

    Crown areas are rasterised on a 2 m grid and smoothed over ~10 m, the footprint that matters to a
    GNSS antenna seeing satellites at 30–60° elevation above crowns 10–20 m high.
    """
    xmin, ymin, xmax, ymax = bounds_m
    nx, ny = int((xmax - xmin) / CANOPY_CELL_M) + 1, int((ymax - ymin) / CANOPY_CELL_M) + 1
    crowns = stand.volume_tree >= 0
    c = stand.volume_centre_m[crowns]
    r = stand.volume_radii_m[crowns, 0]
    grid = np.zeros((ny, nx))
    ix = np.clip(((c[:, 0] - xmin) / CANOPY_CELL_M).astype(int), 0, nx - 1)
    iy = np.clip(((c[:, 1] - ymin) / CANOPY_CELL_M).astype(int), 0, ny - 1)
    np.add.at(grid, (iy, ix), np.pi * r**2 / CANOPY_CELL_M**2)
    # Factor 3: satellites sit 30-60° above the horizon, so their paths cross ~3x the vertical crown area.
    cover = 1 - np.exp(-3.0 * gaussian_filter(grid, sigma=10.0 / CANOPY_CELL_M, mode="constant"))
    jx = np.clip(((xy_m[:, 0] - xmin) / CANOPY_CELL_M).astype(int), 0, nx - 1)
    jy = np.clip(((xy_m[:, 1] - ymin) / CANOPY_CELL_M).astype(int), 0, ny - 1)
    return cover[jy, jx]


def _gauss_markov(
    n_components: int, duration_s: float, correlation_s: float, t: F64, t0: float, rng: np.random.Generator
) -> F64:
    """Unit-variance, smooth, correlated noise (n, k): AR(1) filtered twice at 1 Hz, cubic to ``t``."""
    n = int(np.ceil(duration_s)) + 4
    phi = np.exp(-1.0 / correlation_s)
    out = np.empty((n, n_components))
    for k in range(n_components):
        w = rng.standard_normal(n + 400)
        for _ in range(2):
            w = lfilter([1.0], [1.0, -phi], w)
        w = w[400:]  # drop the filters' warm-up
        out[:, k] = (w - w.mean()) / max(w.std(), 1e-12)
    return CubicSpline(np.arange(n) - 1.0, out, axis=0)(t - t0)


def _envelope(cover: F64, t: F64, degrade_s: float, recover_s: float) -> F64:
    """Smooth 0…1 degradation state: follows the canopy quickly down, recovers slowly."""
    out = np.empty_like(cover)
    state = cover[0]
    dts = np.diff(t, prepend=t[0])
    for i, (c, dt) in enumerate(zip(cover, dts)):
        tau = degrade_s if c > state else recover_s
        state += (c - state) * (1 - np.exp(-dt / tau))
        out[i] = state
    return out


def navigation_solution(
    scene: Scene, truth: Trajectory, stand: Stand, bounds_m: tuple[float, float, float, float], rng: np.random.Generator
) -> tuple[Trajectory, dict[str, F64]]:
    """The erroneous trajectory the GNSS-IMU delivers, with its reported 1-σ columns.

    Returns the trajectory and the injected errors per sample: ``dxyz_m`` (n, 3) and ``drpy_deg`` (n, 3).
    """
    cover = canopy_cover(stand, truth.xyz_m[:, :2], bounds_m)
    # A few crowns nearby cost a receiver little; from ~60 % cover on it has lost most fixes.
    degradation = np.clip((cover - 0.15) / 0.45, 0.0, 1.0)
    nav, injected = navigation_with_degradation(truth, degradation, scene.gnss, rng)
    return nav, {**injected, "canopy_cover": cover}


def navigation_with_degradation(
    truth: Trajectory, degradation: F64, g: GnssSection, rng: np.random.Generator
) -> tuple[Trajectory, dict[str, F64]]:
    """The GNSS-IMU solution given how degraded its reception is per sample (0 open sky … 1 lost).

    Returns the trajectory (with reported 1-σ columns) and ``dxyz_m``, ``drpy_deg``, ``envelope`` per sample.
    """
    t = truth.time_s
    # The solution's state evolves at 10 Hz; computing the envelope there is plenty.
    t10 = t[::20]
    env = np.interp(t, t10, _envelope(degradation[::20], t10, g.degrade_s, g.recover_s))
    duration = t[-1] - t[0]
    unit = _gauss_markov(6, duration, g.correlation_s, t, t[0], rng)
    sig_xy = g.open_sigma_xy_m + (g.canopy_sigma_xy_m - g.open_sigma_xy_m) * env
    sig_z = g.open_sigma_z_m + (g.canopy_sigma_z_m - g.open_sigma_z_m) * env
    sig_yaw = 0.005 + (g.canopy_sigma_yaw_deg - 0.005) * env
    sig_rp = 0.003 + (g.canopy_sigma_roll_pitch_deg - 0.003) * env
    dxyz = np.column_stack([sig_xy * unit[:, 0], sig_xy * unit[:, 1], sig_z * unit[:, 2]])
    drpy = np.column_stack([sig_rp * unit[:, 3], sig_rp * unit[:, 4], sig_yaw * unit[:, 5]])
    # Jumps: a wrong fix under canopy shifts the solution within ~0.5 s; it decays as the filter recovers.
    n_jumps = rng.poisson(g.jumps_per_min * duration / 60.0)
    for tj in rng.uniform(t[0], t[-1], n_jumps):
        j = min(int(np.searchsorted(t, tj)), len(t) - 1)
        if env[j] < 0.5:
            continue
        step = rng.normal(0, g.jump_size_m, 2)
        rise = expit((t - tj) / 0.1)
        decay = np.exp(-np.clip(t - tj, 0, None) / (3 * g.correlation_s))
        dxyz[:, :2] += (rise * decay)[:, None] * step
    # The solution's own 1-σ: right in trend, wrong in detail (slowly varying log-normal factor).
    fudge = np.exp(g.sigma_report_error * _gauss_markov(2, duration, 60.0, t, t[0], rng))
    sigma_xyz = np.column_stack([sig_xy * fudge[:, 0], sig_xy * fudge[:, 0], sig_z * fudge[:, 0]])
    sigma_rpy = np.column_stack([sig_rp * fudge[:, 1], sig_rp * fudge[:, 1], sig_yaw * fudge[:, 1]])
    # Attitude error applied in the world frame (heading error rotates about the vertical).
    rot = rotation_from_rpy_deg(drpy) * truth.rotations
    nav = Trajectory(t, truth.xyz_m + dxyz, rot.as_quat(), truth.origin_m, sigma_xyz, sigma_rpy)
    return nav, {"dxyz_m": dxyz, "drpy_deg": drpy, "envelope": env}
