"""Stem observations: what the front-end hands the pose graph.

A stem seen on two passes is two arcs in time, and under trajectory error two circles 0.2–1 m apart.
Fitting one circle to both would average them into a bad one; dropping one would lose the very
evidence the correction needs. So the correction slice is clustered generously into stem
*candidates* (both offset arcs of a tree may fall into one, or into two: either is fine), each
candidate is split where its points pause in time (passes), and every pass gets its own circle
(:mod:`.pass_circles`). The back-end associates observations across passes from their centres, radii,
arcs and times.

Layout: :class:`Observations` holds flat per-observation arrays and, in CSR form, the points of every
observation (``offsets[k]:offsets[k + 1]`` into the flat point arrays), in local coordinates.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from ..config import ObservationConfig, StemConfig
from ..geometry.circles import radius_search_range
from ..geometry.normals import stem_surface_mask
from ..geometry.pose import Trajectory
from .pass_circles import BandFit, band_threshold, borrowed_radius_circles, candidate_passes, pass_circles
from .quality import RADIUS_PRIOR, quality_flags
from .slices import SlicePoints

__all__ = ["Observations", "build_observations"]

logger = logging.getLogger(__name__)

Points3 = NDArray[np.float64]  # (n, 3) metres


# The columns of an Observations table: one value per observation, and one per point row.
_PER_OBSERVATION = (
    "t_start_s",
    "t_end_s",
    "t_mid_s",
    "centre_xy_m",
    "z_m",
    "radius_m",
    "arc_fraction",
    "rmse_m",
    "n_points",
    "n_inliers",
    "tilt_xy",
    "quality",
    "band",
)
_PER_POINT = ("xyz_m", "gps_time_s", "inlier", "point_index")


@dataclass(frozen=True)
class Observations:
    """Every pass over every stem candidate, with its own circle, and its points.

    Per observation (n rows)
    ------------------------
    id : (n,) int64, 0 … n−1 (the row).
    candidate_id : (n,) int64, the correction-slice cluster it came from (observations of one candidate
        are likely, not certainly, one tree; other trees' observations can be the same tree too).
    t_start_s, t_end_s, t_mid_s : (n,) time window of the points and its middle, seconds.
    centre_xy_m : (n, 2) circle centre at height ``z_m``, local metres.
    z_m : (n,) height of the centre: ground at the centre + the slice middle, local metres.
    radius_m : (n,) circle radius, metres.
    arc_fraction : (n,) fraction of the circle covered by the inliers, 0–1.
    rmse_m : (n,) RMS distance of the inliers from the circle, metres.
    n_points : (n,) points of the observation; n_inliers : (n,) of them within the inlier threshold.
    tilt_xy : (n, 2) centre shift per metre of height (stem lean) fitted with the circle.
    quality : (n,) uint8 bit flags as in :data:`forestslam.frontend.quality.QUALITY_FLAGS`.
    band : (n,) int64 band of the stem column the observation was fitted in (row of ``bands_m``).

    Points (N rows, CSR)
    --------------------
    offsets : (n + 1,) int64; observation k owns rows ``offsets[k]:offsets[k + 1]``.
    xyz_m : (N, 3) local coordinates (the cloud's georeferencing).
    gps_time_s : (N,) point times.
    inlier : (N,) bool, within the inlier threshold of the observation's circle.
    point_index : (N,) int64 index of the point in the source cloud.
    origin_m : (3,) local origin of ``xyz_m`` and the centres, world metres.
    bands_m : (b, 2) the bands' lower and upper heights above ground, metres.
    """

    id: NDArray[np.int64]
    candidate_id: NDArray[np.int64]
    t_start_s: NDArray[np.float64]
    t_end_s: NDArray[np.float64]
    t_mid_s: NDArray[np.float64]
    centre_xy_m: NDArray[np.float64]
    z_m: NDArray[np.float64]
    radius_m: NDArray[np.float64]
    arc_fraction: NDArray[np.float64]
    rmse_m: NDArray[np.float64]
    n_points: NDArray[np.int64]
    n_inliers: NDArray[np.int64]
    tilt_xy: NDArray[np.float64]
    quality: NDArray[np.uint8]
    band: NDArray[np.int64]
    offsets: NDArray[np.int64]
    xyz_m: Points3
    gps_time_s: NDArray[np.float64]
    inlier: NDArray[np.bool_]
    point_index: NDArray[np.int64]
    origin_m: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    bands_m: NDArray[np.float64] = field(default_factory=lambda: np.array([[3.0, 3.5]]))

    def __post_init__(self) -> None:
        n = len(self.id)
        m = int(np.asarray(self.offsets)[-1]) if len(self.offsets) else 0
        shapes = {
            "candidate_id": (n,),
            "t_start_s": (n,),
            "t_end_s": (n,),
            "t_mid_s": (n,),
            "centre_xy_m": (n, 2),
            "z_m": (n,),
            "radius_m": (n,),
            "arc_fraction": (n,),
            "rmse_m": (n,),
            "n_points": (n,),
            "n_inliers": (n,),
            "tilt_xy": (n, 2),
            "quality": (n,),
            "band": (n,),
            "offsets": (n + 1,),
            "xyz_m": (m, 3),
            "gps_time_s": (m,),
            "inlier": (m,),
            "point_index": (m,),
            "origin_m": (3,),
        }
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            if value is None:
                continue
            a = np.array(value)
            if name == "bands_m":
                a = a.reshape(-1, 2)
            if name in shapes and a.shape != shapes[name]:
                raise ValueError(f"Observations.{name} has shape {a.shape}, expected {shapes[name]}")
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    def __len__(self) -> int:
        return int(self.id.shape[0])

    def rows(self, k: int) -> slice:
        """The rows of observation ``k`` in the flat point arrays."""
        return slice(int(self.offsets[k]), int(self.offsets[k + 1]))

    @property
    def observation_of_point(self) -> NDArray[np.int64]:
        """(N,) the observation each point row belongs to."""
        return np.repeat(np.arange(len(self)), np.diff(self.offsets))

    @staticmethod
    def empty(origin_m=None, bands_m=((3.0, 3.5),)) -> "Observations":
        f, i, xy = np.empty(0), np.empty(0, np.int64), np.empty((0, 2))
        return Observations(
            id=i,
            candidate_id=i,
            t_start_s=f,
            t_end_s=f,
            t_mid_s=f,
            centre_xy_m=xy,
            z_m=f,
            radius_m=f,
            arc_fraction=f,
            rmse_m=f,
            n_points=i,
            n_inliers=i,
            tilt_xy=xy,
            quality=np.empty(0, np.uint8),
            band=i,
            offsets=np.zeros(1, np.int64),
            xyz_m=np.empty((0, 3)),
            gps_time_s=f,
            inlier=np.empty(0, bool),
            point_index=i,
            origin_m=np.zeros(3) if origin_m is None else np.asarray(origin_m, dtype=np.float64),
            bands_m=np.asarray(bands_m, dtype=np.float64),
        )

    def subset(self, keep: NDArray[np.bool_]) -> "Observations":
        """The observations where ``keep`` (n,) is True, with their points; ids renumbered, candidates kept."""
        rows = np.flatnonzero(keep)
        point_rows = (
            np.concatenate([np.arange(self.offsets[k], self.offsets[k + 1]) for k in rows]).astype(np.int64)
            if len(rows)
            else np.empty(0, np.int64)
        )
        offsets = np.concatenate([[0], np.cumsum(np.diff(self.offsets)[rows])]).astype(np.int64)
        return Observations(
            id=np.arange(len(rows), dtype=np.int64),
            offsets=offsets,
            origin_m=self.origin_m,
            bands_m=self.bands_m,
            candidate_id=self.candidate_id[rows],
            **{name: getattr(self, name)[rows] for name in _PER_OBSERVATION},
            **{name: getattr(self, name)[point_rows] for name in _PER_POINT},
        )

    @staticmethod
    def concatenate(parts: "list[Observations]") -> "Observations":
        """One table of several (the bands of one column): rows renumbered, candidates kept apart."""
        first = parts[0]
        n_before = np.cumsum([0] + [len(p) for p in parts])
        m_before = np.cumsum([0] + [int(p.offsets[-1]) for p in parts])
        cand_before = np.cumsum([0] + [int(p.candidate_id.max()) + 1 if len(p) else 0 for p in parts])
        per_obs = (*_PER_OBSERVATION, *_PER_POINT)
        cat = {name: np.concatenate([getattr(p, name) for p in parts]) for name in per_obs}
        offsets = np.concatenate([[0]] + [p.offsets[1:] + m for p, m in zip(parts, m_before)])
        return Observations(
            id=np.arange(n_before[-1], dtype=np.int64),
            candidate_id=np.concatenate([p.candidate_id + c for p, c in zip(parts, cand_before)]),
            offsets=offsets.astype(np.int64),
            origin_m=first.origin_m,
            bands_m=first.bands_m,
            **cat,
        )

    def per_band(self, used: NDArray[np.bool_] | None = None) -> list[dict]:
        """Observations found (and ``used``) in every band: report.json's count per band."""
        found = np.bincount(self.band, minlength=len(self.bands_m))
        out = []
        for b, (lo, hi) in enumerate(self.bands_m):
            row = {"band_m": [float(lo), float(hi)], "found": int(found[b])}
            if used is not None:
                row["used"] = int(np.count_nonzero(used & (self.band == b)))
            out.append(row)
        return out


def build_observations(
    column: SlicePoints,
    cfg: ObservationConfig | None = None,
    stem_cfg: StemConfig | None = None,
    trajectory: Trajectory | None = None,
    origin_m=None,
    bands_m=((3.0, 3.5),),
    surface_mask: NDArray[np.bool_] | None = None,
) -> Observations:
    """Observations of stems in the column: per band, candidates → passes → one circle per pass.

    Parameters
    ----------
    column : points of the stem column (e.g. 1.0–4.0 m above ground) with gps_time.
    cfg : observation parameters; defaults when None.
    stem_cfg : stem parameters (normals, DBSCAN core count, RANSAC, inside test); defaults when None.
    trajectory : when given, the scanner's position tells which side of a short arc the stem lies on;
        its ``origin_m`` may differ from the points' (both are honoured).
    origin_m : (3,) local origin of the column points, world metres; default: the trajectory's origin
        (or zeros without one).
    bands_m : (lower, upper) heights above ground of the bands (:attr:`SliceConfig.correction_bands_m`);
        each band is fitted on its own, its centres reported at its middle height.
    surface_mask : (len(column),) the column's stem-surface points when already known.

    Returns
    -------
    Observations
        Per band, the observations whose circle passes: diameter in [min, max], arc ≥
        ``cfg.min_arc_fraction``, RMSE ≤ ``cfg.max_rmse_m``, ≥ ``cfg.min_points`` inliers, few points of
        the same pass inside; plus passes too short for a radius, fitted with the radius of the nearest
        observation within ``cfg.prior_search_m`` (flag ``RADIUS_PRIOR``).
    """
    cfg = cfg if cfg is not None else ObservationConfig()
    stem_cfg = stem_cfg if stem_cfg is not None else StemConfig()
    if origin_m is None:
        origin = trajectory.origin_m.copy() if trajectory is not None else np.zeros(3)
    else:
        origin = np.asarray(origin_m, dtype=np.float64).reshape(3)
    bands = np.asarray(bands_m, dtype=np.float64).reshape(-1, 2)
    if column.gps_time_s is None:
        raise ValueError("observations need gps_time for every point: the cloud has none")
    if len(column) < cfg.min_points:
        return Observations.empty(origin, bands)
    # Normals once over the whole column: a band's edge keeps its neighbours above and below.
    surface = (
        stem_surface_mask(column.xyz_m, stem_cfg.normal_neighbours, stem_cfg.max_normal_z)
        if surface_mask is None
        else np.asarray(surface_mask, dtype=bool)
    )
    parts = []
    for b, (lo, hi) in enumerate(bands):
        in_band = (column.height_above_ground_m >= lo) & (column.height_above_ground_m < hi)
        band = column.subset(in_band) if not in_band.all() else column
        part = _band_observations(band, surface[in_band], cfg, stem_cfg, trajectory, origin, 0.5 * (lo + hi), hi - lo)
        parts.append(dataclasses.replace(part, band=np.full(len(part), b, np.int64), bands_m=bands))
    obs = Observations.concatenate(parts)
    logger.info(
        "observations: %d in %d band(s) (%s)",
        len(obs),
        len(bands),
        ", ".join(f"{lo:.1f}-{hi:.1f} m: {r['found']}" for (lo, hi), r in zip(bands, obs.per_band())),
    )
    return obs


def _band_observations(
    band: SlicePoints,
    surface: NDArray[np.bool_],
    cfg: ObservationConfig,
    stem_cfg: StemConfig,
    trajectory: Trajectory | None,
    origin: NDArray[np.float64],
    middle_m: float,
    height_m: float,
) -> Observations:
    """The observations of one band (``height_m`` tall), centres at ``middle_m`` above ground."""
    min_extent = cfg.min_height_fraction * height_m
    if len(band) < cfg.min_points:
        return Observations.empty(origin)
    # 1. Stem surface, 2. generous candidates, 3. passes of each candidate (and the stems within a pass).
    pts = band.subset(surface)
    passes = candidate_passes(pts, cfg, stem_cfg)
    rng = np.random.default_rng(0)
    r_range = radius_search_range(cfg.min_diameter_m, cfg.max_diameter_m)
    threshold = band_threshold(pts, passes, stem_cfg, r_range, middle_m, rng)
    all_tree = cKDTree(band.xyz_m[:, :2])
    ctx = BandFit(pts, band, all_tree, cfg, stem_cfg, middle_m, min_extent, threshold, r_range, rng)
    # 4. One circle per pass, 5. the passes too short for a radius borrow their neighbour's.
    found, leftovers = pass_circles(passes, ctx)
    n_free = len(found)
    borrowed_radius_circles(found, leftovers, ctx, trajectory, origin)
    logger.debug(
        "band at %.2f m: %d observations from %d passes over %d candidates (%d with a borrowed radius; "
        "inlier threshold %.1f mm)",
        middle_m,
        len(found),
        len(passes),
        len({c for c, _ in passes}),
        len(found) - n_free,
        1000 * threshold,
    )
    if not found:
        return Observations.empty(origin)
    return _assemble(found, pts, cfg, trajectory, origin, middle_m)


def _assemble(
    found,
    pts: SlicePoints,
    cfg: ObservationConfig,
    trajectory: Trajectory | None,
    origin: NDArray[np.float64],
    middle_m: float,
) -> Observations:
    """Flat arrays and the CSR point layout from the accepted (candidate, points, inlier, fit) rows."""
    n = len(found)
    sizes = np.array([len(idx) for _, idx, _, _, _ in found], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    flat = np.concatenate([idx for _, idx, _, _, _ in found])
    inlier = np.concatenate([inl for _, _, inl, _, _ in found])
    point_times = pts.gps_time_s
    assert point_times is not None  # the band's, with times
    times = point_times[flat]
    t_start = np.array([point_times[idx][inl].min() for _, idx, inl, _, _ in found])
    t_end = np.array([point_times[idx][inl].max() for _, idx, inl, _, _ in found])
    t_mid = (t_start + t_end) / 2
    fits = [fit for _, _, _, fit, _ in found]
    ground = np.array([np.median(pts.xyz_m[idx, 2] - pts.height_above_ground_m[idx]) for _, idx, _, _, _ in found])
    arc = np.array([f.arc_fraction for f in fits])
    rmse = np.array([f.rmse_m for f in fits])
    n_in = np.array([int(inl.sum()) for _, _, inl, _, _ in found], dtype=np.int64)
    quality = quality_flags(arc, rmse, n_in, cfg.max_rmse_m, cfg.min_points)
    quality[np.array([prior for *_, prior in found])] |= RADIUS_PRIOR
    xyz = pts.xyz_m[flat]
    return Observations(
        id=np.arange(n, dtype=np.int64),
        candidate_id=np.array([c for c, _, _, _, _ in found], dtype=np.int64),
        t_start_s=t_start,
        t_end_s=t_end,
        t_mid_s=t_mid,
        centre_xy_m=np.array([f.centre_xy_m for f in fits]),
        z_m=ground + middle_m,
        radius_m=np.array([f.radius_m for f in fits]),
        arc_fraction=arc,
        rmse_m=rmse,
        n_points=sizes,
        n_inliers=n_in,
        tilt_xy=np.array([f.tilt_xy for f in fits]),
        quality=quality,
        band=np.zeros(n, np.int64),
        offsets=offsets,
        xyz_m=xyz,
        gps_time_s=times,
        inlier=inlier,
        point_index=pts.index[flat],
        origin_m=origin,
    )
