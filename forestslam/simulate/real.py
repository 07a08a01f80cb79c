"""Re-simulation: a real forest cloud taken as the true world, scanned again along a synthetic MLS survey.

The simulator's stems are ideal; a real cloud has irregular stems, branches, undergrowth and its own
shadows. Here a real cloud (no trajectory, no times) is the truth, and a survey of it is rebuilt:

1. ground under the cloud (its DTM, smoothed) → the platform's height;
2. lanes along x across the cloud, back and forth, joined by U-turns outside the cloud's x extent, with
   open road before and after → the truth trajectory (200 Hz, heading along travel, roll = pitch = 0:
   a walker keeps the scanner upright);
3. a 2-D profiler on each lane, scan plane vertical and across the lane: every real point falls in the
   profile nearest along track; per (profile, beam-angle bin) only the nearest point within range is
   kept, and a nearer point also hides its neighbours' cells over the patch it stands for → the
   points each lane sees, stamped with their profile's time (a point seen from two lanes appears twice);
4. a smooth GNSS-IMU error, good on the road and degrading over the stand → the navigation trajectory;
5. georeferencing with it: p_err = T_nav(t) · T_true(t)⁻¹ · p_true.

Slab and bins, and what they imply
----------------------------------
At 1 m/s and 50 profiles/s the profiles lie 2 cm apart, so each one owns a 2 cm slab of the cloud;
at 0.25° a beam bin is 2.2 cm tall at 5 m and 13 cm at 30 m. The profiler cannot see more than one
point per (profile, bin); where the real cloud is denser (near the scanner, dense TLS) it is thinned to
the profiler's pattern, and where it is sparser (far off, thinned TLS, the TLS's own shadows) bins stay
empty: the re-simulated cloud is a subset of the real one, never denser than either, and no beam hits
what the real scanner did not record. Profiles are taken on the lanes' straights only, not in turns.

A 2 cm slab of a cloud with 2-6 cm spacing holds few points of each stem, so "nearest per bin" alone lets
much of a stem's far side through the gaps of its near side. Each point therefore also stands for a
surface patch ``point_footprint_m`` across and hides the cells that patch covers (±h profiles along
track; across the beam as many bins as the patch spans, given its normal, so ground seen edge-on hides
little) when it lies more than that size nearer. Measured, share of the stem points 1-4 m up that lie on
the side facing away from the lane, nearest-per-bin alone → with the 8 cm footprint: pine_plot 43 → 19 %,
MLSSparseCloud 31 → 11 %, LPine1 24 → 5 %; of what is left, half (LPine1) to two thirds (pine_plot)
has no real near-side point within 5 cm (a TLS shadow: nothing there can hide it). The price: 45-60 %
of the points kept, fewer ground returns far off (rough ground at grazing incidence hides itself a
little too much), and silhouettes eroded by about half the footprint (a 30 cm stem 3 m off is seen over
±73° instead of ±90°). No range noise is added: the real points carry their scanner's own.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter, minimum_filter

from ..config import Config, _check_value, param
from ..errors import ConfigError
from ..geometry.pose import Trajectory, reproject_points
from .forest import Terrain
from .gnss import navigation_with_degradation
from .platform import _arc, _curvature, _line
from .scene import GnssSection

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
Points3 = NDArray[np.float64]  # (n, 3) metres

GPS_WEEK_S = 604800.0
ADJUSTED_STANDARD_OFFSET_S = 1e9
RESIMULATED_FILES = ("survey.laz", "trajectory.csv", "truth_trajectory.csv", "reference_stems.csv", "resimulation.json")
_MAX_FOOTPRINT_BINS = 12  # a patch this close covers many bins; wider filters only cost time
_CLEAR_BAND_M = (0.3, 2.5)  # what a walker bumps into: stems, shrubs, low branches


@dataclass(frozen=True)
class ResimulationParams:
    """How the synthetic survey of a real cloud is laid out, scanned and disturbed.

    Lanes: ``lane_y_m`` when given (the cloud's local frame); else ``lane_count`` lanes, ``lane_spacing_m``
    apart (0: spread from ``lane_margin_m`` outside the cloud's south edge to as far outside its north
    edge), lanes inside the cloud moved to the clearest walking line within a quarter spacing.
    """

    lane_count: int = param(3, "1", "lanes across the cloud, back and forth (when lane_y_m is empty)", 1, 100)
    lane_spacing_m: float = param(0.0, "m", "distance between lanes (0: spread across the cloud's width)", 0.0, 100.0)
    lane_y_m: tuple = param(
        (), "m", "explicit lane y positions in the cloud's local frame (overrides count and spacing)"
    )
    lane_margin_m: float = param(
        1.0, "m", "first and last automatic lane lie this far outside the cloud's y extent", -50.0, 50.0
    )
    lane_overrun_m: float = param(3.0, "m", "lanes run this far beyond the cloud's x extent before turning", 0.5, 50.0)
    road_offset_m: float = param(15.0, "m", "open road this far west (or east) of the lanes' ends", 2.0, 500.0)
    road_length_m: float = param(20.0, "m", "open road driven before entering and after leaving the stand", 0.0, 1000.0)
    speed_mps: float = param(1.0, "m/s", "walking speed on the lanes (backpack-like)", 0.2, 10.0)
    rate_hz: float = param(200.0, "Hz", "trajectory sampling rate", 10.0, 2000.0)
    profile_rate_hz: float = param(50.0, "Hz", "2-D profiles per second", 1.0, 500.0)
    angular_step_deg: float = param(0.25, "deg", "angle between beams within a profile", 0.02, 10.0)
    min_range_m: float = param(0.5, "m", "closest return", 0.0, 10.0)
    max_range_m: float = param(30.0, "m", "farthest return", 1.0, 1000.0)
    blind_sector_deg: float = param(60.0, "deg", "sector around nadir hidden by the operator", 0.0, 180.0)
    point_footprint_m: float = param(
        0.08,
        "m",
        "surface patch a real point stands for when it hides what lies behind it (0: nearest per bin only)",
        0.0,
        1.0,
    )
    sensor_height_m: float = param(1.6, "m", "scanner (body origin) height above ground", 0.3, 5.0)
    canopy_margin_m: float = param(
        3.0,
        "m",
        "the canopy over the cloud reaches this far beyond its extent (crowns overhang the edge lanes)",
        0.0,
        100.0,
    )
    gnss: GnssSection = field(default_factory=lambda: GnssSection(canopy_sigma_xy_m=0.35, degrade_s=5.0))
    origin_m: tuple = param((385000.0, 6790000.0, 0.0), "m", "EPSG:3067 world position of the cloud's local (0, 0, 0)")
    gps_week: int = param(2450, "week", "GPS week of the survey", 0, 5000)
    start_sow_s: float = param(302400.0, "s", "GPS seconds of week at the survey start", 0.0, 604800.0)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name != "gnss":
                object.__setattr__(self, f.name, _check_value(f"resimulation.{f.name}", f, getattr(self, f.name)))
        for f in dataclasses.fields(self.gnss):
            _check_value(f"resimulation.gnss.{f.name}", f, getattr(self.gnss, f.name))
        if len(self.origin_m) != 3:
            raise ConfigError(f"resimulation.origin_m must have 3 values (x, y, z), got {len(self.origin_m)}")
        lanes = np.asarray(self.lane_y_m, dtype=np.float64)
        if lanes.size and not np.all(np.diff(lanes) >= 1.0):
            raise ConfigError(
                f"resimulation.lane_y_m = {list(self.lane_y_m)} m must increase by at least 1 m "
                "from lane to lane (the U-turns between them turn left)"
            )
        if self.min_range_m >= self.max_range_m:
            raise ConfigError(
                f"resimulation.min_range_m = {self.min_range_m} m must be below "
                f"resimulation.max_range_m = {self.max_range_m} m"
            )


@dataclass(frozen=True)
class ResimulatedSurvey:
    """A re-simulated survey of a real cloud, local coordinates around ``origin_m``.

    Attributes
    ----------
    xyz_m : (n, 3) points georeferenced with ``navigation`` (the erroneous trajectory).
    gps_time_s : (n,) time of each point's profile, adjusted standard GPS time, sorted.
    true_xyz_m : (n, 3) the same points where they really are: rows ``real_index`` of the input cloud.
    real_index : (n,) row of each point in the input cloud (a point seen from two lanes appears twice).
    lane : (n,) lane each point was seen from, 0 = first driven.
    lane_y_m : (lanes,) y of each lane, local metres.
    lane_time_s : (lanes, 2) start and end time of each lane's straight (where it scans).
    truth, navigation : the platform's true trajectory and the GNSS-IMU solution (with 1-σ columns).
    ground : the ground the platform walked on (the cloud's DTM, smoothed).
    reference : the stems forestslam's front-end finds in the true points (``id, x, y, z, dbh``, ...).
    injected_error : per trajectory sample, ``dxyz_m`` (n, 3), ``drpy_deg`` (n, 3), ``canopy`` and
        ``envelope`` (0 open … 1 canopy).
    cloud_bounds_m : (xmin, ymin, xmax, ymax) of the input cloud, local metres.
    summary : counts and error statistics, JSON-ready.
    """

    params: ResimulationParams
    seed: int
    origin_m: F64
    xyz_m: Points3
    gps_time_s: F64
    true_xyz_m: Points3
    real_index: I64
    lane: NDArray[np.uint8]
    lane_y_m: F64
    lane_time_s: F64
    truth: Trajectory
    navigation: Trajectory
    ground: Terrain
    reference: dict[str, np.ndarray]
    injected_error: dict[str, F64]
    cloud_bounds_m: tuple[float, float, float, float]
    summary: dict

    def over_cloud(self) -> NDArray[np.bool_]:
        """(samples,) True where the platform is on a lane within the cloud's x extent: stems in view
        (lanes along the cloud's edges count, though they lie outside its y extent)."""
        t, x = self.truth.time_s, self.truth.xyz_m[:, 0]
        xmin, _, xmax, _ = self.cloud_bounds_m
        on_lane = np.zeros(len(t), bool)
        for t_start, t_end in self.lane_time_s:
            on_lane |= (t >= t_start) & (t <= t_end)
        return on_lane & (x >= xmin) & (x <= xmax)


# --- 1. ground --------------------------------------------------------------------------------------
def ground_from_cloud(xyz_m: Points3, smooth_m: float = 1.0) -> Terrain:
    """The ground under a cloud, for the platform to walk on: forestslam's DTM filter (lowest point per
    half cell, coarse-to-fine plane windows), smoothed over ``smooth_m`` as a walker's gait is.

    A plain per-cell minimum is not enough: clouds segmented into trees (LPine1) keep ground returns only
    around the stem bases, so most cells' lowest point is a branch metres up; the filter's plane windows
    bridge them. Outside the cloud the heights continue as the edge values (:meth:`Terrain.height`).
    """
    from ..frontend.ground import DtmAccumulator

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


# --- 3. scanning with occlusion ----------------------------------------------------------------------
def surface_normals(xyz_m: Points3, neighbours: int = 16) -> Points3:
    """(n, 3) unit surface normal of every point, from its ``neighbours`` nearest (open3d, PCA)."""
    import open3d as o3d  # heavy: imported only where normals are needed

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz_m - xyz_m.mean(axis=0)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(int(neighbours)))
    return np.asarray(pcd.normals, dtype=np.float64)


def scan_lane(
    xyz_m: Points3, scanner_xyz_m: Points3, left_sign: float, params: ResimulationParams, normals: Points3 | None = None
) -> tuple[I64, I64]:
    """The points a 2-D profiler sees from one lane, and the profile each is seen in.

    Parameters
    ----------
    xyz_m : (n, 3) the true cloud, local metres.
    scanner_xyz_m : (K, 3) the scanner at each profile of the lane, in time order, on a line along x
        (the scan plane of profile k is x = scanner_xyz_m[k, 0]).
    left_sign : +1 when the lane heads east (the scanner's left is +y), -1 when it heads west.
    params : ranges, angular step, blind sector, point footprint.
    normals : (n, 3) unit surface normals (:func:`surface_normals`): a patch seen edge-on (ground far
        off) spans fewer bins than one facing the scanner; None takes every patch as facing it.

    Returns
    -------
    point_index, profile_index : (m,) rows of ``xyz_m`` kept and the profile (row of ``scanner_xyz_m``)
        each was seen in; at most one point per (profile, angle bin), none beyond ``max_range_m``.
    """
    p = params
    K = len(scanner_xyz_m)
    # Each point falls in the profile nearest along track.
    ax = scanner_xyz_m[:, 0]
    order = np.argsort(ax, kind="stable")
    ax_sorted = ax[order]
    i = np.clip(np.searchsorted(ax_sorted, xyz_m[:, 0]), 1, K - 1)
    nearer_left = np.abs(xyz_m[:, 0] - ax_sorted[i - 1]) <= np.abs(ax_sorted[i] - xyz_m[:, 0])
    k = order[np.where(nearer_left, i - 1, i)]
    d = xyz_m - scanner_xyz_m[k]
    rng = np.linalg.norm(d, axis=1)
    # Beam angle in the scan plane, from nadir through the scanner's left, up, and right.
    phi = (np.arctan2(d[:, 2], left_sign * d[:, 1]) + np.pi / 2) % (2 * np.pi)
    step = np.radians(p.angular_step_deg)
    n_bins = int(np.ceil(2 * np.pi / step - 1e-9))
    j = np.minimum((phi / step).astype(np.int64), n_bins - 1)
    half_blind = np.radians(p.blind_sector_deg) / 2
    candidate = np.flatnonzero(
        (rng >= p.min_range_m) & (rng <= p.max_range_m) & (phi >= half_blind) & (phi <= 2 * np.pi - half_blind)
    )
    # The nearest point per (profile, bin): what the beam hits first.
    cell = k[candidate] * n_bins + j[candidate]
    by_cell = np.lexsort((rng[candidate], cell))
    c = cell[by_cell]
    first = np.concatenate([[True], c[1:] != c[:-1]]) if len(c) else np.zeros(0, bool)
    kept = candidate[by_cell[first]]
    if p.point_footprint_m > 0 and len(kept):
        # The patch's extent across the beam within the scan plane: s·√(1 − (n·e)²), e ⟂ beam in plane.
        across = np.ones(len(kept))
        if normals is not None:
            dy, dz = d[kept, 1], d[kept, 2]
            n_dot_e = (normals[kept, 2] * dy - normals[kept, 1] * dz) / np.maximum(np.hypot(dy, dz), 1e-12)
            across = np.sqrt(np.clip(1.0 - n_dot_e**2, 0.0, 1.0))
        spacing = p.speed_mps / p.profile_rate_hz
        visible = _not_hidden(
            k[kept], j[kept], rng[kept], across * p.point_footprint_m, n_bins, p.point_footprint_m, spacing, step
        )
        kept = kept[visible]
    kept = kept[np.lexsort((phi[kept], k[kept]))]  # the scanner's order: profile by profile, beam by beam
    return kept, k[kept]


def _not_hidden(
    k: I64, j: I64, rng: F64, across_m: F64, n_bins: int, footprint_m: float, spacing_m: float, step_rad: float
) -> NDArray[np.bool_]:
    """Whether each cell's nearest point survives its neighbours' patches: a point hides the cells its
    patch covers (±h profiles along track, ±a bins for its extent ``across_m`` across the beam, more as
    it nears) if it lies more than ``footprint_m`` nearer; that tolerance keeps a surface from hiding
    its own next return."""
    h = int(footprint_m / (2 * spacing_m))
    a = np.minimum((across_m / (2 * rng * step_rad)).astype(np.int64), _MAX_FOOTPRINT_BINS)
    k = k - k.min()  # only the profiles that saw something
    n_profiles = int(k.max()) + 1
    nearest = np.full((n_profiles, n_bins), np.inf)
    for width in np.unique(a):
        mine = a == width
        image = np.full((n_profiles, n_bins), np.inf)
        image[k[mine], j[mine]] = rng[mine]
        # Along track the lane ends; around the circle the bins wrap (through the blind sector).
        spread = minimum_filter(image, size=(2 * h + 1, 2 * int(width) + 1), mode=("constant", "wrap"), cval=np.inf)
        np.minimum(nearest, spread, out=nearest)
    return rng <= nearest[k, j] + footprint_m


# --- 4. GNSS-IMU error ------------------------------------------------------------------------------
def canopy_over_cloud(xy_m: F64, bounds_m: tuple[float, float, float, float], margin_m: float) -> F64:
    """1 where the platform is under the stand's canopy (the cloud's extent grown by ``margin_m``), else 0."""
    xmin, ymin, xmax, ymax = bounds_m
    inside = (
        (xy_m[:, 0] >= xmin - margin_m)
        & (xy_m[:, 0] <= xmax + margin_m)
        & (xy_m[:, 1] >= ymin - margin_m)
        & (xy_m[:, 1] <= ymax + margin_m)
    )
    return inside.astype(np.float64)


def navigation_over_canopy(
    truth: Trajectory, canopy: F64, gnss: GnssSection, rng: np.random.Generator
) -> tuple[Trajectory, dict[str, F64]]:
    """The erroneous trajectory a GNSS-IMU delivers, as :func:`forestslam.simulate.gnss.navigation_solution`
    builds it, with the canopy given per sample (0 open … 1 closed) instead of from simulated crowns.

    Returns the trajectory (with reported 1-σ columns) and the injected errors per sample.
    """
    nav, injected = navigation_with_degradation(truth, canopy, gnss, rng)
    return nav, {**injected, "canopy": canopy}


# --- 5. the whole re-simulation ----------------------------------------------------------------------
def resimulate(
    xyz_m: Points3,
    seed: int,
    params: ResimulationParams | None = None,
    *,
    reference_config: Config | None = None,
    with_reference: bool = True,
) -> ResimulatedSurvey:
    """Re-simulate an MLS survey of a real cloud taken as the true world.

    Parameters
    ----------
    xyz_m : (n, 3) float64 the real cloud in local metres (any frame with z up; x along the lanes).
    seed : seeds the GNSS-IMU error, the only random part (the same seed gives the same survey).
    params : layout, scanner and GNSS parameters; defaults when None.
    reference_config : configuration of the front-end that finds the reference stems (default config).
    with_reference : find the reference stems (the front-end on the true points costs a few seconds).

    Returns
    -------
    ResimulatedSurvey
    """
    started = time.perf_counter()
    p = params if params is not None else ResimulationParams()
    xyz_m = np.ascontiguousarray(xyz_m, dtype=np.float64)
    if xyz_m.ndim != 2 or xyz_m.shape[1] != 3 or len(xyz_m) == 0:
        raise ValueError(f"the real cloud must be a non-empty (n, 3) array, got shape {xyz_m.shape}")
    rng = np.random.default_rng(seed)
    lo, hi = xyz_m.min(axis=0), xyz_m.max(axis=0)
    bounds = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
    t0 = p.gps_week * GPS_WEEK_S + p.start_sow_s - ADJUSTED_STANDARD_OFFSET_S

    # 1-2. Ground, lanes, route, truth trajectory.
    ground = ground_from_cloud(xyz_m)
    lane_y = plan_lanes(xyz_m, ground, p)
    route = plan_route(bounds, lane_y, p)
    truth, spans = drive_route(route, ground, p, t0)
    # 3. Scan each lane: its profiles' times, the scanner there, the points it sees.
    normals = surface_normals(xyz_m) if p.point_footprint_m > 0 else None
    parts_index, parts_time, parts_lane = [], [], []
    k0 = np.ceil((spans[:, 0] - t0) * p.profile_rate_hz - 1e-9).astype(np.int64)
    k1 = np.floor((spans[:, 1] - t0) * p.profile_rate_hz + 1e-9).astype(np.int64)
    for lane, (ka, kb) in enumerate(zip(k0, k1)):
        t_profile = t0 + np.arange(ka, kb + 1) / p.profile_rate_hz
        scanner, _ = truth.interpolate(t_profile)
        left_sign = 1.0 if lane % 2 == 0 else -1.0
        idx, prof = scan_lane(xyz_m, scanner, left_sign, p, normals)
        parts_index.append(idx)
        parts_time.append(t_profile[prof])
        parts_lane.append(np.full(len(idx), lane, np.uint8))
    real_index = np.concatenate(parts_index)
    gps_time = np.concatenate(parts_time)
    lane_of = np.concatenate(parts_lane)
    order = np.argsort(gps_time, kind="stable")  # lanes are driven one after the other: already nearly so
    real_index, gps_time, lane_of = real_index[order], gps_time[order], lane_of[order]
    true_xyz = xyz_m[real_index]
    # 4. What the GNSS-IMU makes of the truth.
    canopy = canopy_over_cloud(truth.xyz_m[:, :2], bounds, p.canopy_margin_m)
    navigation, injected = navigation_over_canopy(truth, canopy, p.gnss, rng)
    # 5. Georeference with the erroneous trajectory, as the survey's own processing does.
    xyz_err = reproject_points(true_xyz, gps_time, truth, navigation)
    origin = np.asarray(p.origin_m, dtype=np.float64)
    reference = (
        reference_stems(xyz_m[np.unique(real_index)], origin, reference_config)
        if with_reference
        else _empty_reference()
    )
    survey = ResimulatedSurvey(
        p,
        seed,
        origin,
        xyz_err,
        gps_time,
        true_xyz,
        real_index,
        lane_of,
        lane_y,
        spans,
        truth,
        navigation,
        ground,
        reference,
        injected,
        bounds,
        {},
    )
    summary = summarize(survey, n_real=len(xyz_m))
    summary["generation_time_s"] = round(time.perf_counter() - started, 2)
    return dataclasses.replace(survey, summary=summary)


def reference_stems(true_xyz_m: Points3, origin_m: F64, config: Config | None = None) -> dict[str, np.ndarray]:
    """The stems forestslam's own front-end finds in the true points: the best truth a cloud without a
    tree list has. Its errors (missed, merged or mis-fitted stems) are in the reference too, so a stem
    error measured against it is the correction's error plus the front-end's disagreement with itself
    between a sharp cloud and a corrected one, not an absolute accuracy.

    Returns columns ``id, x, y, z, dbh, arc_fraction, rmse`` (local metres around ``origin_m``).
    """
    from ..frontend.run import run_frontend_points

    stems = run_frontend_points(true_xyz_m, None, config, origin_m=origin_m, observe=False).stems
    return {
        "id": np.array([f"R{i:04d}" for i in stems.id]),
        "x": np.asarray(stems.x_m),
        "y": np.asarray(stems.y_m),
        "z": np.asarray(stems.z_m),
        "dbh": np.asarray(stems.dbh_m),
        "arc_fraction": np.asarray(stems.arc_fraction),
        "rmse": np.asarray(stems.rmse_m),
    }


def _empty_reference() -> dict[str, np.ndarray]:
    return {"id": np.array([], dtype="<U5"), **{k: np.zeros(0) for k in ("x", "y", "z", "dbh", "arc_fraction", "rmse")}}


def summarize(survey: ResimulatedSurvey, n_real: int) -> dict:
    """Counts and error statistics of a re-simulated survey."""
    dxyz = survey.injected_error["dxyz_m"]
    over = survey.over_cloud()
    err_h = np.hypot(dxyz[:, 0], dxyz[:, 1])
    per_lane = np.bincount(survey.lane, minlength=len(survey.lane_y_m))
    ref = survey.reference
    dt = 1.0 / survey.params.rate_hz
    return {
        "points": int(len(survey.gps_time_s)),
        "real_points": int(n_real),
        "real_points_seen": int(len(np.unique(survey.real_index))),
        "duration_s": round(float(survey.truth.time_s[-1] - survey.truth.time_s[0]), 2),
        "time_over_cloud_s": round(float(over.sum() * dt), 2),
        "poses": len(survey.truth),
        "lanes": int(len(survey.lane_y_m)),
        "lane_y_m": [round(float(y), 3) for y in survey.lane_y_m],
        "points_per_lane": [int(c) for c in per_lane],
        "cloud_bounds_m": [round(float(b), 3) for b in survey.cloud_bounds_m],
        "reference_stems": int(len(ref["id"])),
        "reference_stems_dbh_ge_10cm": int(np.count_nonzero(ref["dbh"] >= 0.10)),
        "horizontal_error_over_cloud_m": (
            {"mean": round(float(err_h[over].mean()), 4), "max": round(float(err_h[over].max()), 4)}
            if over.any()
            else None
        ),
        "horizontal_error_m": {"mean": round(float(err_h.mean()), 4), "max": round(float(err_h.max()), 4)},
        "heading_error_deg_max": round(float(np.abs(survey.injected_error["drpy_deg"][:, 2]).max()), 4),
    }


# --- files ------------------------------------------------------------------------------------------
def save_resimulated(outdir: str | Path, survey: ResimulatedSurvey) -> dict[str, Path]:
    """Write the survey as a field campaign's files, ready for ``forestslam correct``.

    ``survey.laz`` (LAS 1.4, point format 6, EPSG:3067, gps_time in adjusted standard GPS time, a
    ``lane`` extra dimension), ``trajectory.csv`` (the GNSS-IMU solution with its 1-σ columns),
    ``truth_trajectory.csv``, ``reference_stems.csv`` (stems found by the front-end in the true points,
    see :func:`reference_stems`; only a header when re-simulated ``with_reference=False``) and
    ``resimulation.json`` (parameters, seed, summary). Trajectories are in adjusted standard GPS time
    too, as the simulator writes them. The folder must exist.

    Returns the written paths by file name.
    """
    from ..io.crs import EPSG_3067_WKT
    from ..io.jsonio import write_json
    from ..io.las_write import write_points
    from ..io.stems_table import write_stem_table
    from ..io.trajectory import write_trajectory

    outdir = Path(outdir)
    paths = {name: outdir / name for name in RESIMULATED_FILES}
    write_points(
        paths["survey.laz"],
        survey.xyz_m + survey.origin_m,
        gps_time_s=survey.gps_time_s,
        gps_time_type="adjusted_standard",
        point_format_id=6,
        version="1.4",
        offsets=np.floor(survey.origin_m / 1000.0) * 1000.0,
        crs_wkt=EPSG_3067_WKT,
        extra_fields={"lane": survey.lane},
        system_identifier="forestslam resimulate",
    )
    write_trajectory(paths["trajectory.csv"], survey.navigation)
    write_trajectory(paths["truth_trajectory.csv"], survey.truth, include_sigmas=False)
    write_stem_table(paths["reference_stems.csv"], survey.reference, origin_m=survey.origin_m)
    write_json(
        paths["resimulation.json"],
        {
            "params": dataclasses.asdict(survey.params),
            "seed": survey.seed,
            "origin_m": survey.origin_m,
            "time_base": {
                "cloud": "adjusted_standard",
                "trajectory": "adjusted_standard",
                "gps_week": survey.params.gps_week,
            },
            "reference": "stems found by forestslam's front-end in the true kept points (reference_stems)",
            "summary": survey.summary,
        },
    )
    return paths
