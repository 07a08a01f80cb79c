"""A simulated MLS survey with known truth: plot → path → scanning → GNSS-IMU error → erroneous cloud.

The cloud is georeferenced with the erroneous navigation solution, exactly as a real survey is:
p_err = T_nav(t) · T_true(t)⁻¹ · p_true, so a stem seen on two passes appears as two offset circles.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from ..errors import ConfigError
from ..geometry.pose import (
    Trajectory,
    inverse_transform_points,
    reproject_points,
    rotation_from_rpy_deg,
    transform_points,
)
from .forest import Stand, Terrain, make_stand, make_terrain, reference_stems
from .gnss import navigation_solution
from .platform import drive, path_duration_s, plan_path, road_x_m
from .scanner import GROUND, KIND_NAMES, STEM, RayScene, build_ray_scene, cast_beams
from .scene import ScannerSection, Scene

F64 = NDArray[np.float64]

SCAN_CHUNK_S = 5.0
GPS_WEEK_S = 604800.0
ADJUSTED_STANDARD_OFFSET_S = 1e9
_REFLECTANCE = np.array([0.0, 0.35, 0.45, 0.4, 0.22, 0.3])  # by hit kind


@dataclass(frozen=True)
class SimulatedSurvey:
    """Everything the simulator produced, in local coordinates around ``origin_m``.

    Points are georeferenced with ``navigation`` (the erroneous trajectory); ``truth`` is the platform's
    real trajectory. ``fields`` holds per-point LAS dimensions (intensity, return_number,
    number_of_returns) and truth labels (truth_class, truth_tree).
    """

    scene: Scene
    seed: int
    origin_m: F64
    xyz_m: F64
    gps_time_s: F64
    fields: dict[str, np.ndarray]
    truth: Trajectory
    navigation: Trajectory
    terrain: Terrain
    stand: Stand
    reference: dict[str, np.ndarray]
    injected_error: dict[str, F64]
    summary: dict

    def true_xyz_m(self, index: slice | NDArray[np.int64] = slice(None)) -> F64:
        """Points re-georeferenced with the truth trajectory: p_true = T_true(t)·T_nav(t)⁻¹·p."""
        return reproject_points(self.xyz_m[index], self.gps_time_s[index], self.navigation, self.truth)


def scene_for_duration(scene: Scene, duration_s: float) -> Scene:
    """The scene with its plot length chosen so the survey lasts about ``duration_s``."""

    def with_length(lx: float) -> Scene:
        return dataclasses.replace(scene, plot=dataclasses.replace(scene.plot, size_x_m=lx))

    # Duration is affine in the lane length: two probes give the line, a third checks it.
    a, b = 20.0, 60.0
    ta, tb = (path_duration_s(with_length(x), plan_path(with_length(x))) for x in (a, b))
    lx = a + (duration_s - ta) * (b - a) / (tb - ta)
    if lx < 5.0:
        shortest = ta - (a - 5.0) * (tb - ta) / (b - a)
        raise ConfigError(
            f"a survey of {duration_s:g} s is too short for scene {scene.name!r}: "
            f"give --duration of at least {math.ceil(shortest)} s"
        )  # rounded up: that one is enough
    return with_length(float(lx))


def simulation_bounds_m(scene: Scene) -> tuple[float, float, float, float]:
    """Extent that terrain, grid and canopy must cover: roads, turns and the scanner's reach."""
    west, east = road_x_m(scene)
    reach = min(scene.scanner.max_range_m, 80.0)
    return (
        west - reach,
        -scene.platform.road_length_m - reach,
        east + reach,
        scene.plot.size_y_m + scene.platform.road_length_m + reach,
    )


def true_terrain(scene: Scene, seed: int) -> Terrain:
    """The terrain a survey of ``scene`` (after :func:`scene_for_duration`) and ``seed`` was simulated on."""
    return make_terrain(scene, simulation_bounds_m(scene), np.random.default_rng(seed))


def _beams(scene: Scene, t_from: float, t_to: float, t_first_profile: float):
    """Beam times, in-profile angles and global beam ids of profiles starting in [t_from, t_to)."""
    sc = scene.scanner
    k0 = int(np.ceil((t_from - t_first_profile) * sc.profile_rate_hz - 1e-9))
    k1 = int(np.ceil((t_to - t_first_profile) * sc.profile_rate_hz - 1e-9))
    n_per = int(round(360.0 / sc.angular_step_deg))
    phi_deg = np.arange(n_per) * sc.angular_step_deg
    # The platform hides a sector around nadir (phi = 270°).
    visible = np.abs(((phi_deg - 270.0) + 180.0) % 360.0 - 180.0) > sc.blind_sector_deg / 2
    j = np.flatnonzero(visible)
    k = np.arange(k0, k1)
    t = t_first_profile + (k[:, None] + phi_deg[j][None, :] / 360.0) / sc.profile_rate_hz
    ids = k[:, None] * n_per + j[None, :]
    return t.ravel(), np.broadcast_to(np.radians(phi_deg[j]), t.shape).ravel(), ids.ravel().astype(np.int64)


def _spinning_beams(scene: Scene, t_from: float, t_to: float, t_first_rotation: float):
    """Firing times, scanner-frame unit directions and global beam ids of rotations starting in [t_from, t_to).

    Rotation k starts at ``t_first_rotation + k / rotation_rate_hz`` with azimuth 0 along scanner x and
    turns towards scanner y; column a (azimuth a·step) fires all channels c (elevations ascending) at
    once, at the column's own time. Beam id (k·n_azimuth + a)·beams + c: unique, in time order.
    """
    sc = scene.scanner
    k0 = int(np.ceil((t_from - t_first_rotation) * sc.rotation_rate_hz - 1e-9))
    k1 = int(np.ceil((t_to - t_first_rotation) * sc.rotation_rate_hz - 1e-9))
    n_az = int(round(360.0 / sc.azimuth_step_deg))
    az_deg = np.arange(n_az) * sc.azimuth_step_deg
    # The operator or platform hides the azimuths [180° - blind/2, 180° + blind/2) around scanner -x.
    off = az_deg - 180.0 + 1e-9
    a = np.flatnonzero((off < -sc.blind_sector_deg / 2) | (off >= sc.blind_sector_deg / 2))
    el = np.radians(np.linspace(sc.elevation_min_deg, sc.elevation_max_deg, sc.beams))
    az = np.radians(az_deg[a])
    column_dirs = np.stack(
        [
            np.cos(el)[None, :] * np.cos(az)[:, None],  # (columns, beams, 3)
            np.cos(el)[None, :] * np.sin(az)[:, None],
            np.broadcast_to(np.sin(el)[None, :], (len(a), sc.beams)),
        ],
        axis=-1,
    )
    k = np.arange(k0, k1)
    t = t_first_rotation + (k[:, None] + az_deg[a][None, :] / 360.0) / sc.rotation_rate_hz
    ids = (k[:, None] * n_az + a[None, :])[:, :, None] * sc.beams + np.arange(sc.beams)[None, None, :]
    t = np.broadcast_to(t[:, :, None], ids.shape).ravel()
    dirs = np.broadcast_to(column_dirs[None], (len(k), *column_dirs.shape)).reshape(-1, 3)
    return t, dirs, ids.ravel().astype(np.int64)


def scanner_mount_rotation(scanner: ScannerSection) -> Rotation:
    """R_body_scanner of the scanner section: Rz(mount_yaw_deg) · Ry(mount_pitch_deg).

    For a profiler the scan plane is scanner y-z, its normal scanner x; a spinning head turns about
    scanner z. E.g. yaw -25°, pitch 10°: the normal points 25° right of forward and 10° down.
    """
    return rotation_from_rpy_deg(np.array([0.0, scanner.mount_pitch_deg, scanner.mount_yaw_deg]))


def scanner_beams(scene: Scene, t_from: float, t_to: float, t_first: float):
    """The scene's scanner's beams of profiles/rotations starting in [t_from, t_to): times (n,) s,
    scanner-frame unit directions (n, 3) and global beam ids (n,), in time order."""
    if scene.scanner.kind == "spinning":
        return _spinning_beams(scene, t_from, t_to, t_first)
    t, phi, ids = _beams(scene, t_from, t_to, t_first)
    return t, np.column_stack([np.zeros_like(phi), np.cos(phi), np.sin(phi)]), ids


def simulate_survey(
    scene: Scene, seed: int, duration_s: float | None = None, progress: Callable[[float, float], None] | None = None
) -> SimulatedSurvey:
    """Simulate a whole survey. ``progress(done_s, total_s)`` is called as scanning advances."""
    started = time.perf_counter()
    if duration_s is not None:
        scene = scene_for_duration(scene, duration_s)
    rng = np.random.default_rng(seed)
    bounds = simulation_bounds_m(scene)
    origin = np.array([scene.plot.origin_e_m, scene.plot.origin_n_m, scene.plot.base_height_m])
    out = scene.output
    t0 = out.gps_week * GPS_WEEK_S + out.start_sow_s - ADJUSTED_STANDARD_OFFSET_S

    # 1. The plot, then the path through it, then the truth trajectory.
    terrain = make_terrain(scene, bounds, rng)  # first draw of rng: see true_terrain()
    stand = make_stand(scene, terrain, rng)
    path = plan_path(scene)
    truth = drive(scene, path, terrain, t0, rng)
    truth = Trajectory(truth.time_s, truth.xyz_m, truth.quat_xyzw, origin)
    # 2. What the GNSS-IMU makes of it.
    navigation, injected = navigation_solution(scene, truth, stand, bounds, rng)
    # 3. Scan, chunk by chunk of time, ray casting in the true world; each chunk's points are
    #    georeferenced with the erroneous trajectory at once, as the survey's own processing did:
    #    p_nav = T_nav(t) · T_true(t)⁻¹ · p_true, with both poses taken once per firing time.
    ray_scene = build_ray_scene(stand, terrain, bounds)
    beam_seed = int(rng.integers(0, 2**63 - 1))
    pts = _scan(scene, ray_scene, truth, navigation, t0, beam_seed, progress)
    xyz_nav, gps_time = pts.pop("xyz_nav"), pts.pop("gps_time")
    reference = reference_stems(stand.trees)
    survey = SimulatedSurvey(
        scene, seed, origin, xyz_nav, gps_time, pts, truth, navigation, terrain, stand, reference, injected, {}
    )
    summary = summarize(survey)
    summary["generation_time_s"] = round(time.perf_counter() - started, 2)
    return dataclasses.replace(survey, summary=summary)


@dataclass(frozen=True)
class _Beams:
    """One chunk's beams in the world, in time order, with the true pose of each firing."""

    time_s: F64  # (n,) firing time of each beam
    ids: NDArray[np.int64]  # (n,) global beam ids
    first: NDArray[np.bool_]  # (n,) True for the first beam of each firing
    firing: NDArray[np.int64]  # (n,) the firing each beam belongs to
    firing_xyz_m: F64  # (f, 3) true position of the body at each firing
    firing_rot: Rotation  # (f,) true attitude at each firing
    origins_m: F64  # (n, 3) where each beam leaves the scanner
    dirs: F64  # (n, 3) unit directions in the world


def _scan(
    scene: Scene,
    ray_scene: RayScene,
    truth: Trajectory,
    navigation: Trajectory,
    t0: float,
    beam_seed: int,
    progress: Callable[[float, float], None] | None,
) -> dict[str, np.ndarray]:
    """Every return of the survey, chunk by chunk of time, georeferenced with ``navigation``."""
    t_end = truth.time_s[-1]
    chunks: list[dict[str, np.ndarray]] = []
    for c0 in np.arange(t0, t_end, SCAN_CHUNK_S):
        c1 = min(c0 + SCAN_CHUNK_S, t_end)
        beams = _fire(scene, truth, c0, c1, t0)
        chunks.append(_georeferenced_returns(scene.scanner, ray_scene, beams, navigation, beam_seed))
        if progress:
            progress(c1 - t0, t_end - t0)
    pts = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
    chunks.clear()
    return pts


def _fire(scene: Scene, truth: Trajectory, c0: float, c1: float, t0: float) -> _Beams:
    """The beams of the profiles/rotations starting in [c0, c1), from the scanner on the true platform."""
    sc = scene.scanner
    t_beam, dir_scanner, ids = scanner_beams(scene, c0, c1, t0)
    keep = t_beam <= truth.time_s[-1]
    t_beam, dir_scanner, ids = t_beam[keep], dir_scanner[keep], ids[keep]
    # Beams are in time order; a spinning head fires all its channels at one time.
    first = np.ones(len(t_beam), dtype=bool)
    first[1:] = t_beam[1:] != t_beam[:-1]
    firing = np.cumsum(first) - 1
    xyz_f, rot_f = truth.interpolate(t_beam[first])
    rot = rot_f[firing]
    dirs = rot.apply(scanner_mount_rotation(sc).apply(dir_scanner))
    lever = np.asarray(sc.lever_arm_m, dtype=np.float64)
    origins = (xyz_f + rot_f.apply(np.tile(lever, (len(xyz_f), 1))))[firing]
    return _Beams(t_beam, ids, first, firing, xyz_f, rot_f, origins, dirs)


def _georeferenced_returns(
    sc: ScannerSection, ray_scene: RayScene, beams: _Beams, navigation: Trajectory, beam_seed: int
) -> dict[str, np.ndarray]:
    """What the beams hit in the true world, each return placed where the navigation solution puts it."""
    b = beams
    rng_m, kind, obj, cos_inc = cast_beams(
        ray_scene,
        b.origins_m,
        b.dirs,
        b.ids,
        seed=beam_seed,
        min_range_m=sc.min_range_m,
        max_range_m=sc.max_range_m,
        range_noise_m=sc.range_noise_m,
        second_return_probability=sc.second_return_probability,
    )
    pts, beam = _returns_to_points(b.origins_m, b.dirs, b.time_s, b.ids, beam_seed, rng_m, kind, obj, cos_inc)
    nav_xyz_f, nav_rot_f = navigation.interpolate(b.time_s[b.first])
    f = b.firing[beam]
    pts["xyz_nav"] = transform_points(
        nav_xyz_f[f], nav_rot_f[f], inverse_transform_points(b.firing_xyz_m[f], b.firing_rot[f], pts.pop("xyz_true"))
    )
    return pts


def _returns_to_points(
    origins, dirs, t_beam, ids, seed, rng_m, kind, obj, cos_inc
) -> tuple[dict[str, np.ndarray], NDArray[np.int64]]:
    """The returns as points in time order (true positions, LAS fields, truth labels), and each one's beam."""
    has = ~np.isnan(rng_m)
    n_ret = has.sum(axis=1)
    b, r = np.nonzero(has)
    order = np.lexsort((r, b))  # time order, first return before second
    b, r = b[order], r[order]
    rng_sel = rng_m[b, r]
    xyz = origins[b] + rng_sel[:, None] * dirs[b]
    k = kind[b, r]
    # Intensity: reflectance, incidence and range falloff, with speckle; energy shared among returns.
    speckle = 0.85 + 0.3 * ((ids[b] * 2654435761 + r * 97 + seed) % 1000) / 1000.0
    inten = 65535 * _REFLECTANCE[k] * np.abs(cos_inc[b, r]) ** 0.7 / (1 + (rng_sel / 40.0) ** 2) * speckle
    inten /= n_ret[b]
    return {
        "xyz_true": xyz,
        "gps_time": t_beam[b],
        "intensity": np.clip(inten, 1, 65535).astype(np.uint16),
        "return_number": (r + 1).astype(np.uint8),
        "number_of_returns": n_ret[b].astype(np.uint8),
        "truth_class": k.astype(np.uint8),
        "truth_tree": obj[b, r].astype(np.int32),
    }, b


def stem_passes(
    survey: SimulatedSurvey, slice_m: tuple[float, float] = (3.0, 3.5), gap_s: float = 1.0, min_points: int = 20
) -> list[tuple[int, NDArray[np.int64]]]:
    """True passes over each stem: (tree, point indices) of stem hits in the slice, split at time gaps."""
    f = survey.fields
    is_stem = f["truth_class"] == STEM
    idx = np.flatnonzero(is_stem)
    tree = f["truth_tree"][idx]
    true_z = survey.true_xyz_m(idx)[:, 2]
    h = true_z - survey.stand.trees.base_z_m[tree]
    sel = (h >= slice_m[0]) & (h < slice_m[1])
    idx, tree = idx[sel], tree[sel]
    order = np.lexsort((survey.gps_time_s[idx], tree))
    idx, tree = idx[order], tree[order]
    t = survey.gps_time_s[idx]
    cut = np.flatnonzero((np.diff(tree) != 0) | (np.diff(t) > gap_s)) + 1
    out = []
    for part in np.split(np.arange(len(idx)), cut):
        if len(part) >= min_points:
            out.append((int(tree[part[0]]), idx[part]))
    return out


def summarize(survey: SimulatedSurvey) -> dict:
    """Counts and the double-stem statistics a closing note or README quotes."""
    f = survey.fields
    passes = stem_passes(survey)
    by_tree: dict[int, list[np.ndarray]] = {}
    for tree, idx in passes:
        disp = (survey.xyz_m[idx] - survey.true_xyz_m(idx))[:, :2].mean(axis=0)
        by_tree.setdefault(tree, []).append(disp)
    offsets = [np.hypot(*(a - b)) for d in by_tree.values() for i, a in enumerate(d) for b in d[i + 1 :]]
    dxyz = survey.injected_error["dxyz_m"]
    err_h = np.hypot(dxyz[:, 0], dxyz[:, 1])
    counts = np.bincount(f["truth_class"], minlength=6)
    ref = survey.reference
    return {
        "points": int(len(survey.gps_time_s)),
        "points_by_class": {KIND_NAMES[k]: int(counts[k]) for k in KIND_NAMES},
        "duration_s": round(float(survey.truth.time_s[-1] - survey.truth.time_s[0]), 2),
        "poses": len(survey.truth),
        "plot_size_m": [survey.scene.plot.size_x_m, survey.scene.plot.size_y_m],
        "stems": int(len(ref["id"])),
        "stems_dbh_ge_10cm": int(np.count_nonzero(ref["dbh"] >= 0.10)),
        "trees_seen_on_2plus_passes": int(sum(len(d) >= 2 for d in by_tree.values())),
        "median_double_stem_offset_m": round(float(np.median(offsets)), 4) if offsets else None,
        "horizontal_error_m": {
            "mean": round(float(err_h.mean()), 4),
            "p95": round(float(np.percentile(err_h, 95)), 4),
            "max": round(float(err_h.max()), 4),
        },
        "heading_error_deg_max": round(float(np.abs(survey.injected_error["drpy_deg"][:, 2]).max()), 4),
        "ground_points": int(counts[GROUND]),
    }
