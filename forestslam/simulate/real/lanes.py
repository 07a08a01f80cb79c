"""Where the walker goes: the ground under the cloud, lanes across it, the route and the truth trajectory."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter

from ...geometry.pose import Trajectory
from ..forest import Terrain
from ..platform import _arc, _curvature, _line
from .params import ResimulationParams

F64 = NDArray[np.float64]
Points3 = NDArray[np.float64]  # (n, 3) metres

_CLEAR_BAND_M = (0.3, 2.5)  # what a walker bumps into: stems, shrubs, low branches


# --- 1. ground --------------------------------------------------------------------------------------
def ground_from_cloud(xyz_m: Points3, smooth_m: float = 1.0) -> Terrain:
    """The ground under a cloud, for the platform to walk on: forestslam's DTM filter (lowest point per
    half cell, coarse-to-fine plane windows), smoothed over ``smooth_m`` as a walker's gait is.

    A plain per-cell minimum is not enough: clouds segmented into trees (LPine1) keep ground returns only
    around the stem bases, so most cells' lowest point is a branch metres up; the filter's plane windows
    bridge them. Outside the cloud the heights continue as the edge values (:meth:`Terrain.height`).
    """
    from ...frontend.ground import DtmAccumulator

    acc = DtmAccumulator()
    acc.add(xyz_m)
    dtm = acc.finish()
    heights = dtm.heights_m
    if smooth_m > 0:
        heights = gaussian_filter(heights, sigma=smooth_m / dtm.cell_m, mode="nearest")
    # GroundModel nodes sit at cell centres; Terrain's at (x0 + j·cell, y0 + i·cell).
    return Terrain(dtm.x0_m + dtm.cell_m / 2, dtm.y0_m + dtm.cell_m / 2, dtm.cell_m, np.array(heights))


# --- 2. lanes, route and truth trajectory ------------------------------------------------------------
def plan_lanes(xyz_m: Points3, ground: Terrain, params: ResimulationParams) -> F64:
    """y of each lane (local metres, ascending order of driving): explicit, or spread and cleared."""
    p = params
    if p.lane_y_m:
        return np.asarray(p.lane_y_m, dtype=np.float64)
    ymin, ymax = float(xyz_m[:, 1].min()), float(xyz_m[:, 1].max())
    n = p.lane_count
    if p.lane_spacing_m > 0:
        centre = 0.5 * (ymin + ymax)
        lanes = centre + (np.arange(n) - (n - 1) / 2) * p.lane_spacing_m
    elif n == 1:
        lanes = np.array([0.5 * (ymin + ymax)])
    else:
        lanes = np.linspace(ymin - p.lane_margin_m, ymax + p.lane_margin_m, n)
    spacing = float(np.min(np.diff(lanes))) if n > 1 else ymax - ymin
    return np.array([_clearest_line(xyz_m, ground, y, 0.25 * spacing) if ymin < y < ymax else y for y in lanes])


def _clearest_line(xyz_m: Points3, ground: Terrain, y_m: float, search_m: float) -> float:
    """The y within ``search_m`` of ``y_m`` whose ±0.5 m corridor holds the fewest points 0.3-2.5 m up."""
    hag = xyz_m[:, 2] - ground.height(xyz_m[:, 0], xyz_m[:, 1])
    y = xyz_m[(hag > _CLEAR_BAND_M[0]) & (hag < _CLEAR_BAND_M[1]), 1]
    step = 0.05
    candidates = y_m + np.arange(-search_m, search_m + step / 2, step)
    ys = np.sort(y)
    count = np.searchsorted(ys, candidates + 0.5) - np.searchsorted(ys, candidates - 0.5)
    best = np.flatnonzero(count == count.min())
    return float(candidates[best[np.argmin(np.abs(candidates[best] - y_m))]])


@dataclass(frozen=True)
class Route:
    """The path's centreline and where on it each lane's straight lies."""

    path_m: F64  # (m, 2) dense polyline, local metres
    lane_s_m: F64  # (lanes, 2) arc length at the start and end of each lane's straight
    lane_y_m: F64  # (lanes,)


def plan_route(bounds_m: tuple[float, float, float, float], lane_y_m: F64, params: ResimulationParams) -> Route:
    """Road north → quarter turn into lane 0 heading east → lanes back and forth, U-turns beyond the
    cloud's x extent → out onto the road on the side the last lane heads to, north again."""
    xmin, _, xmax, _ = bounds_m
    p = params
    xa, xb = xmin - p.lane_overrun_m, xmax + p.lane_overrun_m
    west, east = xa - p.road_offset_m, xb + p.road_offset_m
    rc = min(4.0, p.road_offset_m / 2)  # road ↔ lane quarter turns
    L = p.road_length_m
    lanes = np.asarray(lane_y_m, dtype=np.float64)
    pieces: list[F64] = []
    lane_pieces: list[int] = []
    y0 = lanes[0]
    pieces.append(_line(np.array([west, y0 - rc - L]), np.array([west, y0 - rc])))
    pieces.append(_arc(np.array([west + rc, y0 - rc]), rc, np.pi, np.pi / 2))
    x_start = west + rc
    for i, y in enumerate(lanes):
        east_bound = i % 2 == 0
        x_end = xb if east_bound else xa
        lane_pieces.append(len(pieces))
        pieces.append(_line(np.array([x_start, y]), np.array([x_end, y])))
        if i + 1 < len(lanes):
            r_u = 0.5 * (lanes[i + 1] - y)
            if east_bound:
                pieces.append(_arc(np.array([xb, y + r_u]), r_u, -np.pi / 2, np.pi / 2))
            else:
                pieces.append(_arc(np.array([xa, y + r_u]), r_u, 3 * np.pi / 2, np.pi / 2))
            x_start = x_end
    y_last = lanes[-1]
    if len(lanes) % 2 == 1:  # heading east
        pieces.append(_line(np.array([xb, y_last]), np.array([east - rc, y_last])))
        pieces.append(_arc(np.array([east - rc, y_last + rc]), rc, -np.pi / 2, 0.0))
        pieces.append(_line(np.array([east, y_last + rc]), np.array([east, y_last + rc + L])))
    else:  # heading west
        pieces.append(_line(np.array([xa, y_last]), np.array([west + rc, y_last])))
        pieces.append(_arc(np.array([west + rc, y_last + rc]), rc, -np.pi / 2, -np.pi))
        pieces.append(_line(np.array([west, y_last + rc]), np.array([west, y_last + rc + L])))
    # Arc length of every piece's ends, before duplicates at the joints are dropped.
    lengths = [float(np.hypot(*np.diff(pc, axis=0).T).sum()) for pc in pieces]
    joints = np.concatenate([[0.0], np.cumsum(lengths)])
    lane_s = np.array([[joints[k], joints[k + 1]] for k in lane_pieces])
    path = np.concatenate(pieces)
    keep = np.concatenate([[True], np.hypot(*np.diff(path, axis=0).T) > 1e-9])
    return Route(path[keep], lane_s, lanes)


def drive_route(route: Route, ground: Terrain, params: ResimulationParams, t0_s: float) -> tuple[Trajectory, F64]:
    """The truth trajectory along ``route`` from ``t0_s``: steady walking speed, slower in turns and at
    the two ends, heading along the path, roll = pitch = 0, height ``sensor_height_m`` above the ground.

    Returns the trajectory and (lanes, 2) the times at the start and end of each lane's straight.
    """
    p = params
    path = route.path_m
    seg = np.hypot(*np.diff(path, axis=0).T)
    s_path = np.concatenate([[0.0], np.cumsum(seg)])
    # Slower where the path bends (smoothed over ~2 m), gentle start and stop (over ~3 s of walking).
    kappa = np.convolve(_curvature(path), np.ones(41) / 41, mode="same")
    v = p.speed_mps / (1 + 3.0 * kappa)
    ramp = 3.0 * p.speed_mps
    v = v * np.clip(np.minimum(s_path, s_path[-1] - s_path) / ramp, 0.15, 1.0) ** 0.5
    t_path = np.concatenate([[0.0], np.cumsum(seg / (0.5 * (v[1:] + v[:-1])))])
    t = np.arange(0.0, t_path[-1], 1.0 / p.rate_hz)
    s = np.interp(t, t_path, s_path)
    x, y = np.interp(s, s_path, path[:, 0]), np.interp(s, s_path, path[:, 1])
    hx = np.interp(s + 0.5, s_path, path[:, 0]) - np.interp(s - 0.5, s_path, path[:, 0])
    hy = np.interp(s + 0.5, s_path, path[:, 1]) - np.interp(s - 0.5, s_path, path[:, 1])
    yaw_deg = np.degrees(np.unwrap(np.arctan2(hy, hx)))
    z = ground.height(x, y) + p.sensor_height_m
    rpy = np.column_stack([np.zeros_like(t), np.zeros_like(t), yaw_deg])
    truth = Trajectory.from_rpy(t0_s + t, np.column_stack([x, y, z]), rpy, origin_m=np.asarray(p.origin_m, float))
    return truth, t0_s + np.interp(route.lane_s_m, s_path, t_path)
