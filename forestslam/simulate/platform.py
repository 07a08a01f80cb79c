"""The platform's true path: road → lanes back and forth through the stand → road, driven at 200 Hz.

Lanes run along x; U-turns happen just outside the plot; the survey starts (after a short static
initialisation) and ends on open forest roads west or east of the plot. Roll and pitch follow the
terrain under the wheels (or the walker's sway); yaw follows the path.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..geometry.pose import Trajectory
from .forest import Terrain, lane_y_m
from .scene import Scene

F64 = NDArray[np.float64]

PATH_STEP_M = 0.05
STATIC_START_S = 2.0


def _arc(centre: F64, radius: float, a0: float, a1: float) -> F64:
    n = max(int(abs(a1 - a0) * radius / PATH_STEP_M), 2)
    a = np.linspace(a0, a1, n)
    return centre + radius * np.column_stack([np.cos(a), np.sin(a)])


def _line(p0: F64, p1: F64) -> F64:
    n = max(int(np.hypot(*(p1 - p0)) / PATH_STEP_M), 2)
    return p0 + np.linspace(0, 1, n)[:, None] * (p1 - p0)


def road_x_m(scene: Scene) -> tuple[float, float]:
    """x of the west and east roads."""
    lanes = lane_y_m(scene)
    r_u = (lanes[1] - lanes[0]) / 2 if len(lanes) > 1 else 3.0
    off = max(scene.platform.road_offset_m, r_u + 3.0)
    return -off, scene.plot.size_x_m + off


def plan_path(scene: Scene) -> F64:
    """The path's centreline as a dense (n, 2) polyline, local metres."""
    lanes = lane_y_m(scene)
    lx = scene.plot.size_x_m
    west, east = road_x_m(scene)
    rc = min(4.0, (0 - west) / 2)  # road ↔ lane quarter turns
    r_u = (lanes[1] - lanes[0]) / 2 if len(lanes) > 1 else 3.0
    road_len = scene.platform.road_length_m
    pieces = []
    # Road, heading north, then a right turn into lane 0 heading east.
    y0 = lanes[0]
    pieces.append(_line(np.array([west, y0 - rc - road_len]), np.array([west, y0 - rc])))
    pieces.append(_arc(np.array([west + rc, y0 - rc]), rc, np.pi, np.pi / 2))
    x_start = west + rc
    for i, y in enumerate(lanes):
        east_bound = i % 2 == 0
        xa, xb = (x_start, lx + 1.0) if east_bound else (x_start, -1.0)
        pieces.append(_line(np.array([xa, y]), np.array([xb, y])))
        if i + 1 < len(lanes):
            if east_bound:
                pieces.append(_arc(np.array([lx + 1.0, y + r_u]), r_u, -np.pi / 2, np.pi / 2))
                x_start = lx + 1.0
            else:
                pieces.append(_arc(np.array([-1.0, y + r_u]), r_u, 3 * np.pi / 2, np.pi / 2))
                x_start = -1.0
    # Leave the stand onto the road on the side we are heading to, and drive on.
    y_last = lanes[-1]
    if len(lanes) % 2 == 1:  # heading east
        pieces.append(_line(np.array([lx + 1.0, y_last]), np.array([east - rc, y_last])))
        pieces.append(_arc(np.array([east - rc, y_last + rc]), rc, -np.pi / 2, 0.0))
        pieces.append(_line(np.array([east, y_last + rc]), np.array([east, y_last + rc + road_len])))
    else:  # heading west
        pieces.append(_line(np.array([-1.0, y_last]), np.array([west + rc, y_last])))
        pieces.append(_arc(np.array([west + rc, y_last + rc]), rc, -np.pi / 2, -np.pi))
        pieces.append(_line(np.array([west, y_last + rc]), np.array([west, y_last + rc + road_len])))
    path = np.concatenate(pieces)
    keep = np.concatenate([[True], np.hypot(*np.diff(path, axis=0).T) > 1e-9])
    return path[keep]


def path_duration_s(scene: Scene, path: F64) -> float:
    """Time the platform needs for the path, static start included."""
    _, seg_dt = _speed_profile(scene, path)
    return STATIC_START_S + float(seg_dt.sum())


def _curvature(path: F64) -> F64:
    d = np.gradient(path, axis=0)
    dd = np.gradient(d, axis=0)
    speed = np.hypot(d[:, 0], d[:, 1])
    return np.abs(d[:, 0] * dd[:, 1] - d[:, 1] * dd[:, 0]) / np.maximum(speed, 1e-12) ** 3


def _speed_profile(scene: Scene, path: F64) -> tuple[F64, F64]:
    """Speed at each path vertex (slower in turns, gentle start and stop) and time per segment."""
    v0 = scene.platform.speed_mps
    kappa = np.convolve(_curvature(path), np.ones(41) / 41, mode="same")
    v = v0 / (1 + 3.0 * kappa)
    seg = np.hypot(*np.diff(path, axis=0).T)
    s = np.concatenate([[0], np.cumsum(seg)])
    ramp = 3.0 * v0  # accelerate over ~3 s worth of distance at the ends
    v = v * np.clip(np.minimum(s, s[-1] - s) / ramp, 0.15, 1.0) ** 0.5
    seg_dt = seg / (0.5 * (v[1:] + v[:-1]))
    return v, seg_dt


def drive(scene: Scene, path: F64, terrain: Terrain, t0_s: float, rng: np.random.Generator) -> Trajectory:
    """Sample the platform's true pose along the path at ``platform.rate_hz``, starting at ``t0_s``."""
    pf = scene.platform
    _, seg_dt = _speed_profile(scene, path)
    t_path = STATIC_START_S + np.concatenate([[0], np.cumsum(seg_dt)])
    dt = 1.0 / pf.rate_hz
    t = np.arange(0, t_path[-1], dt)
    s_path = np.concatenate([[0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    s = np.interp(t, t_path, s_path, left=0.0)
    x = np.interp(s, s_path, path[:, 0])
    y = np.interp(s, s_path, path[:, 1])
    # Heading of the centreline, then a gentle lateral wander of the driver.
    hx = np.interp(s + 0.5, s_path, path[:, 0]) - np.interp(s - 0.5, s_path, path[:, 0])
    hy = np.interp(s + 0.5, s_path, path[:, 1]) - np.interp(s - 0.5, s_path, path[:, 1])
    heading = np.unwrap(np.arctan2(hy, hx))
    ph = rng.uniform(0, 2 * np.pi, 2)
    wander = 0.25 * np.sin(2 * np.pi * s / 23.0 + ph[0]) + 0.1 * np.sin(2 * np.pi * s / 7.3 + ph[1])
    x = x - np.sin(heading) * wander
    y = y + np.cos(heading) * wander
    # Yaw follows the actual motion (smoothed so the static start keeps its heading).
    yaw = np.unwrap(np.arctan2(np.gradient(y), np.gradient(x)))
    moving = np.hypot(np.gradient(x), np.gradient(y)) > 1e-6 * dt
    yaw = np.interp(t, t[moving], yaw[moving]) if moving.any() else heading
    kernel = np.ones(21) / 21
    yaw = np.convolve(np.pad(yaw, 10, mode="edge"), kernel, mode="valid")
    # Attitude from the terrain under a ~1 m wheelbase: slope along and across the heading.
    fx, fy = np.cos(yaw), np.sin(yaw)
    half = 0.5
    dh_fwd = terrain.height(x + half * fx, y + half * fy) - terrain.height(x - half * fx, y - half * fy)
    dh_left = terrain.height(x - half * fy, y + half * fx) - terrain.height(x + half * fy, y - half * fx)
    pitch = -np.degrees(np.arctan2(dh_fwd, 2 * half))  # nose up uphill = negative pitch (Ry convention)
    roll = np.degrees(np.arctan2(dh_left, 2 * half))  # left side higher = positive roll
    z = terrain.height(x, y) + pf.sensor_height_m
    # Platform dynamics: ATV vibration or the walker's sway and bounce.
    moving_f = (t > STATIC_START_S).astype(np.float64)
    ph = rng.uniform(0, 2 * np.pi, 6)
    if pf.kind == "backpack":
        f_step = 1.8
        roll = roll + moving_f * 1.5 * np.sin(np.pi * f_step * t + ph[0])
        pitch = pitch + moving_f * 0.8 * np.sin(2 * np.pi * f_step * t + ph[1])
        z = z + moving_f * 0.03 * np.sin(2 * np.pi * f_step * t + ph[2])
    else:
        roll = roll + moving_f * (
            0.25 * np.sin(2 * np.pi * 2.3 * t + ph[0]) + 0.1 * np.sin(2 * np.pi * 5.1 * t + ph[1])
        )
        pitch = pitch + moving_f * (
            0.2 * np.sin(2 * np.pi * 1.7 * t + ph[2]) + 0.1 * np.sin(2 * np.pi * 4.3 * t + ph[3])
        )
        z = z + moving_f * 0.01 * np.sin(2 * np.pi * 3.1 * t + ph[4])
    rpy = np.column_stack([roll, pitch, np.degrees(yaw)])
    return Trajectory.from_rpy(t0_s + t, np.column_stack([x, y, z]), rpy)
