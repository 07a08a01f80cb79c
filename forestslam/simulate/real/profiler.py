"""A 2-D profiler on each lane, with occlusion: the real points each lane sees, and when."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import minimum_filter

from ...geometry.pose import Trajectory
from .params import ResimulationParams

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
Points3 = NDArray[np.float64]  # (n, 3) metres

_MAX_FOOTPRINT_BINS = 12  # a patch this close covers many bins; wider filters only cost time


def scan_lanes(
    xyz_m: Points3, truth: Trajectory, lane_time_s: F64, t0_s: float, params: ResimulationParams
) -> tuple[I64, F64, NDArray[np.uint8]]:
    """The profiles along every lane's straight, on the ``profile_rate_hz`` grid from ``t0_s``, and what each sees.

    Returns the row of each point kept in ``xyz_m``, the time of its profile and its lane, in time order
    (a point seen from two lanes appears twice).
    """
    p = params
    normals = surface_normals(xyz_m) if p.point_footprint_m > 0 else None
    parts_index, parts_time, parts_lane = [], [], []
    k0 = np.ceil((lane_time_s[:, 0] - t0_s) * p.profile_rate_hz - 1e-9).astype(np.int64)
    k1 = np.floor((lane_time_s[:, 1] - t0_s) * p.profile_rate_hz + 1e-9).astype(np.int64)
    for lane, (ka, kb) in enumerate(zip(k0, k1)):
        t_profile = t0_s + np.arange(ka, kb + 1) / p.profile_rate_hz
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
    return real_index[order], gps_time[order], lane_of[order]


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
