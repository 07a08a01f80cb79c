"""The plot: terrain heightfield, stems (taper, lean, sweep, bark relief), branches, crowns, undergrowth.

All coordinates are local metres with the plot's south-west corner at (0, 0) and z relative to
``plot.base_height_m``. Everything here is geometry with an exact answer: the reference stem table and
the true terrain come straight from these objects.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from ..errors import ConfigError
from .scene import SPECIES, Scene

F64 = NDArray[np.float64]

TERRAIN_CELL_M = 0.25  # heightfield resolution: finer than micro-relief wavelengths / 3
STEM_SEGMENT_M = 0.5  # stems are chains of truncated cones this long
BARK_HARMONICS = 4


@dataclass(frozen=True)
class Terrain:
    """A heightfield on a regular grid; the true terrain *is* its bilinear interpolation."""

    x0_m: float
    y0_m: float
    cell_m: float
    heights_m: F64  # (ny, nx)

    @property
    def max_height_m(self) -> float:
        return float(self.heights_m.max())

    def height(self, x: F64, y: F64) -> F64:
        """Terrain height at local (x, y), bilinear; points outside the grid take the edge value."""
        ny, nx = self.heights_m.shape
        fx = np.clip((np.asarray(x) - self.x0_m) / self.cell_m, 0, nx - 1.000001)
        fy = np.clip((np.asarray(y) - self.y0_m) / self.cell_m, 0, ny - 1.000001)
        ix, iy = fx.astype(np.int64), fy.astype(np.int64)
        wx, wy = fx - ix, fy - iy
        h = self.heights_m
        return (h[iy, ix] * (1 - wx) + h[iy, ix + 1] * wx) * (1 - wy) + (
            h[iy + 1, ix] * (1 - wx) + h[iy + 1, ix + 1] * wx
        ) * wy


def make_terrain(scene: Scene, bounds_m: tuple[float, float, float, float], rng: np.random.Generator) -> Terrain:
    """Plane of the scene's slope plus rolling relief and micro-relief (random waves)."""
    xmin, ymin, xmax, ymax = bounds_m
    t = scene.terrain
    xs = np.arange(xmin, xmax + TERRAIN_CELL_M, TERRAIN_CELL_M)
    ys = np.arange(ymin, ymax + TERRAIN_CELL_M, TERRAIN_CELL_M)
    gx, gy = np.meshgrid(xs, ys)
    az = np.radians(t.slope_azimuth_deg)
    grad = np.tan(np.radians(t.slope_deg))
    h = grad * (np.sin(az) * gx + np.cos(az) * gy)
    for amplitude, (lo, hi), count in ((t.relief_m, (10.0, 40.0), 5), (t.micro_relief_m, (0.8, 3.0), 12)):
        if amplitude <= 0:
            continue
        wavelengths = rng.uniform(lo, hi, count)
        angles = rng.uniform(0, 2 * np.pi, count)
        phases = rng.uniform(0, 2 * np.pi, count)
        for lam, ang, ph in zip(wavelengths, angles, phases):
            k = 2 * np.pi / lam
            h += amplitude / np.sqrt(count) * np.sin(k * (np.cos(ang) * gx + np.sin(ang) * gy) + ph)
    return Terrain(float(xs[0]), float(ys[0]), TERRAIN_CELL_M, h)


@dataclass(frozen=True)
class Trees:
    """Per-tree geometry (n_trees rows): where the stem stands, how thick, tall and leaning it is."""

    xy_m: F64  # (t, 2) stem base position
    base_z_m: F64  # (t,) terrain height at the base
    dbh_m: F64  # (t,)
    height_m: F64  # (t,)
    lean_deg: F64  # (t,)
    lean_azimuth_rad: F64  # (t,) direction of lean, counter-clockwise from east
    species: NDArray[np.str_]  # (t,)
    bark_amp_m: F64  # (t, BARK_HARMONICS)
    bark_freq: F64  # (t, BARK_HARMONICS, 2) angular (1/rad) and axial (rad/m) frequencies
    bark_phase: F64  # (t, BARK_HARMONICS)

    def __len__(self) -> int:
        return int(self.dbh_m.shape[0])

    def axis_point(self, tree: NDArray[np.int64], height_above_base_m: F64) -> F64:
        """Points on the stems' axes at given heights above their bases (vertical coordinate), (n, 3)."""
        tree = np.asarray(tree)
        h = np.asarray(height_above_base_m, dtype=np.float64)
        lean_tan = np.tan(np.radians(self.lean_deg[tree]))
        dx, dy = _sweep_m(h, lean_tan, self.lean_azimuth_rad[tree])
        return np.column_stack([self.xy_m[tree, 0] + dx, self.xy_m[tree, 1] + dy, self.base_z_m[tree] + h])

    def radius_at(self, tree: NDArray[np.int64], height_above_base_m: F64) -> F64:
        """Smooth (bark relief excluded) stem radius at given heights above base."""
        tree = np.asarray(tree)
        h = np.asarray(height_above_base_m, dtype=np.float64)
        return taper_radius(self.dbh_m[tree] / 2, self.height_m[tree], h)

    def bark_relief_m(self, tree: NDArray[np.int64], theta_rad: F64, s_m: F64) -> F64:
        """Radial bark relief at angle theta around the axis and axial distance s (arrays of one length)."""
        fq = self.bark_freq[tree]
        arg = (
            fq[..., 0] * np.asarray(theta_rad)[:, None] + fq[..., 1] * np.asarray(s_m)[:, None] + self.bark_phase[tree]
        )
        return np.sum(self.bark_amp_m[tree] * np.sin(arg), axis=1)


@dataclass(frozen=True)
class Stand:
    """The trees and the primitives the ray caster intersects: stem cones, branch cylinders, turbid volumes."""

    trees: Trees
    # stem segments (truncated cones along the axis)
    seg_tree: NDArray[np.int64]
    seg_p0_m: F64  # (s, 3) axis start
    seg_p1_m: F64  # (s, 3) axis end
    seg_r0_m: F64  # (s,)
    seg_r1_m: F64  # (s,)
    seg_h0_m: F64  # (s,) height above base of p0 (for bark relief)
    # branches (cylinders)
    branch_tree: NDArray[np.int64]
    branch_p0_m: F64
    branch_p1_m: F64
    branch_r_m: F64
    # turbid volumes: crowns and shrubs (vertical spheroids)
    volume_tree: NDArray[np.int64]  # tree index, or -1 for a shrub
    volume_centre_m: F64
    volume_radii_m: F64  # (v, 2) horizontal and vertical semi-axes
    volume_extinction_per_m: F64


def taper_radius(r_dbh_m: F64, height_m: F64, h_m: F64) -> F64:
    """Stem radius at height h above base: concave taper with butt swell, r(1.3 m) = r_dbh exactly."""
    rel = np.clip((height_m - h_m) / (height_m - 1.3), 0.0, None)
    swell = (1 + 0.25 * np.exp(-np.clip(h_m, 0, None) / 0.45)) / (1 + 0.25 * np.exp(-1.3 / 0.45))
    return np.maximum(r_dbh_m * rel**0.75 * swell, 0.004)


def _sweep_m(h: F64, lean_tan: F64, lean_az: F64) -> tuple[F64, F64]:
    """Horizontal offset of the axis at height h: straight lean plus a gentle S-shaped sweep."""
    sweep = 0.012 * np.sin(2 * np.pi * h / 7.0) * (h > 0)
    dx = (lean_tan * h + sweep) * np.cos(lean_az) - sweep * 0.5 * np.sin(lean_az)
    dy = (lean_tan * h + sweep) * np.sin(lean_az) + sweep * 0.5 * np.cos(lean_az)
    return dx, dy


def lane_y_m(scene: Scene) -> F64:
    """y of each driving lane across the plot."""
    n = scene.platform.lane_count
    return (np.arange(n) + 0.5) * scene.plot.size_y_m / n


def _place_stems(scene: Scene, n: int, rng: np.random.Generator) -> F64:
    """Dart throwing with a minimum spacing, keeping the driving lanes clear."""
    p, st = scene.plot, scene.stand
    lanes = lane_y_m(scene)
    accepted: list[np.ndarray] = []
    tree = None
    attempts = 0
    batch = max(256, n)
    while len(accepted) < n and attempts < 60:
        attempts += 1
        cand = rng.uniform((0, 0), (p.size_x_m, p.size_y_m), (batch, 2))
        clear = np.min(np.abs(cand[:, 1:2] - lanes[None, :]), axis=1) > st.trail_half_width_m
        cand = cand[clear]
        for c in cand:
            if tree is not None and tree.query_ball_point(c, st.min_spacing_m, return_length=True) > 0:
                continue
            if accepted and np.min(np.hypot(*(np.asarray(accepted[-64:]) - c).T)) < st.min_spacing_m:
                continue
            accepted.append(c)
            if len(accepted) % 256 == 0:
                tree = cKDTree(np.asarray(accepted))
            if len(accepted) >= n:
                break
    return np.asarray(accepted, dtype=np.float64).reshape(-1, 2)


def _draw_dbh(scene: Scene, n: int, rng: np.random.Generator) -> F64:
    """Gamma-distributed DBH (right-skewed like boreal stands), truncated to [min, max]."""
    st = scene.stand
    mean, sd = st.dbh_mean_m, max(st.dbh_sd_m, 1e-4)
    shape, scale = (mean / sd) ** 2, sd**2 / mean
    out = np.empty(0)
    while out.size < n:
        d = rng.gamma(shape, scale, 4 * n + 16)
        out = np.concatenate([out, d[(d >= st.dbh_min_m) & (d <= st.dbh_max_m)]])
    return out[:n]


def make_stand(scene: Scene, terrain: Terrain, rng: np.random.Generator) -> Stand:
    """Draw trees, then break each into the primitives the ray caster intersects."""
    st, p = scene.stand, scene.plot
    area_ha = p.size_x_m * p.size_y_m / 1e4
    xy = _place_stems(scene, int(round(st.density_per_ha * area_ha)), rng)
    n = len(xy)
    if n == 0:
        raise ConfigError(
            f"scene {scene.name!r}: a {p.size_x_m:g} x {p.size_y_m:g} m plot at {st.density_per_ha:g} stems/ha "
            f"holds no tree (trails and spacing leave no room): enlarge [plot] or raise stand.density_per_ha"
        )
    weights = np.asarray(st.species_weights, dtype=float)
    species = rng.choice(np.asarray(st.species), size=n, p=weights / weights.sum())
    dbh = _draw_dbh(scene, n, rng)
    d_cm = dbh * 100
    na = np.array([SPECIES[s].naslund_a for s in species])
    nb = np.array([SPECIES[s].naslund_b for s in species])
    height = 1.3 + (d_cm / (na + nb * d_cm)) ** 2 * rng.uniform(0.9, 1.1, n)
    height = np.maximum(height, 2.5)
    lean = rng.uniform(0, st.lean_max_deg, n)
    lean_az = rng.uniform(0, 2 * np.pi, n)
    base_z = terrain.height(xy[:, 0], xy[:, 1])
    bark_amp = st.bark_roughness_m * rng.uniform(0.3, 1.0, (n, BARK_HARMONICS)) / np.sqrt(BARK_HARMONICS)
    bark_freq = np.stack(
        [rng.integers(5, 40, (n, BARK_HARMONICS)).astype(float), rng.uniform(2.0, 12.0, (n, BARK_HARMONICS))], axis=-1
    )
    bark_phase = rng.uniform(0, 2 * np.pi, (n, BARK_HARMONICS))
    trees = Trees(xy, base_z, dbh, height, lean, lean_az, species, bark_amp, bark_freq, bark_phase)
    return Stand(trees, *_stem_segments(trees), *_branches(scene, trees, rng), *_volumes(scene, trees, terrain, rng))


def _stem_segments(stand: Trees):
    trees, h0s, h1s = [], [], []
    for i, H in enumerate(stand.height_m):
        # Start 0.3 m below the base so sloped ground never shows a gap under the stem.
        edges = np.arange(-0.3, 0.92 * H, STEM_SEGMENT_M)
        edges = np.append(edges, 0.92 * H)
        trees.append(np.full(len(edges) - 1, i))
        h0s.append(edges[:-1])
        h1s.append(edges[1:])
    tree = np.concatenate(trees)
    h0, h1 = np.concatenate(h0s), np.concatenate(h1s)
    p0 = stand.axis_point(tree, h0)
    p1 = stand.axis_point(tree, h1)
    r0 = stand.radius_at(tree, np.maximum(h0, 0))
    r1 = stand.radius_at(tree, np.maximum(h1, 0))
    return tree.astype(np.int64), p0, p1, r0, r1, h0


def _branches(scene: Scene, stand: Trees, rng: np.random.Generator):
    trees, p0s, p1s, rs = [], [], [], []
    for i in range(len(stand.dbh_m)):
        sp = SPECIES[str(stand.species[i])]
        H = stand.height_m[i]
        crown_base = sp.crown_base_fraction * H
        crown_r = sp.crown_radius_m * (0.6 + 2.0 * stand.dbh_m[i])
        for h in np.arange(1.8, 0.92 * H, sp.whorl_spacing_m) + rng.uniform(0, sp.whorl_spacing_m):
            live = h >= crown_base
            if not live and rng.random() > scene.stand.dead_branch_probability:
                continue
            k = sp.branches_per_whorl if live else int(rng.integers(1, sp.branches_per_whorl + 1))
            az = rng.uniform(0, 2 * np.pi) + np.arange(k) * 2 * np.pi / k + rng.normal(0, 0.3, k)
            if live:
                length = crown_r * np.clip((H - h) / max(H - crown_base, 0.5), 0.15, 1.0) * rng.uniform(0.7, 1.1, k)
                elev = np.radians(rng.uniform(*sp.live_branch_elevation_deg, k))
            else:
                length = rng.uniform(0.15, 0.8, k)
                elev = np.radians(rng.uniform(-25, 5, k))
            r_stem = float(stand.radius_at(np.array([i]), np.array([h]))[0])
            radius = np.clip(r_stem * rng.uniform(0.08, 0.2, k), 0.004, 0.03)
            start = stand.axis_point(np.full(k, i), np.full(k, h))
            direction = np.column_stack([np.cos(az) * np.cos(elev), np.sin(az) * np.cos(elev), np.sin(elev)])
            trees.append(np.full(k, i))
            p0s.append(start)
            p1s.append(start + direction * (length + r_stem)[:, None])
            rs.append(radius)
    if not trees:
        return np.empty(0, np.int64), np.empty((0, 3)), np.empty((0, 3)), np.empty(0)
    return (np.concatenate(trees).astype(np.int64), np.concatenate(p0s), np.concatenate(p1s), np.concatenate(rs))


def _volumes(scene: Scene, stand: Trees, terrain: Terrain, rng: np.random.Generator):
    n = len(stand.dbh_m)
    cb = np.array([SPECIES[s].crown_base_fraction for s in stand.species]) * stand.height_m
    crown_r = np.array([SPECIES[s].crown_radius_m for s in stand.species]) * (0.6 + 2.0 * stand.dbh_m)
    ext = np.array([SPECIES[s].foliage_extinction_per_m for s in stand.species])
    half_h = (stand.height_m - cb) / 2
    top_axis = stand.axis_point(np.arange(n), cb + half_h)
    # Crowns: turbid spheroids around the upper stem.
    centres = [top_axis]
    radii = [np.column_stack([crown_r, half_h])]
    exts = [ext]
    owner = [np.arange(n)]
    # Undergrowth: shrubs (dense turbid spheroids near the ground), off the driving lanes.
    p = scene.plot
    m = int(round(scene.stand.shrubs_per_ha * p.size_x_m * p.size_y_m / 1e4))
    if m:
        sxy = rng.uniform((0, 0), (p.size_x_m, p.size_y_m), (m, 2))
        lanes = lane_y_m(scene)
        sxy = sxy[np.min(np.abs(sxy[:, 1:2] - lanes[None, :]), axis=1) > scene.stand.trail_half_width_m * 0.8]
        sh = rng.uniform(0.2, 0.8, len(sxy))  # vertical semi-axis
        sr = rng.uniform(0.25, 0.9, len(sxy))  # horizontal semi-axis
        sz = terrain.height(sxy[:, 0], sxy[:, 1]) + sh * 0.8
        centres.append(np.column_stack([sxy, sz]))
        radii.append(np.column_stack([sr, sh]))
        exts.append(rng.uniform(2.0, 5.0, len(sxy)))
        owner.append(np.full(len(sxy), -1))
    return (
        np.concatenate(owner).astype(np.int64),
        np.concatenate(centres),
        np.concatenate(radii),
        np.concatenate(exts),
    )


def reference_stems(stand: Trees, min_dbh_m: float = 0.0) -> dict[str, np.ndarray]:
    """The true stem table: centre and DBH 1.3 m above the ground at the stem base, local coordinates."""
    keep = np.flatnonzero(stand.dbh_m >= min_dbh_m)
    centre = stand.axis_point(keep, np.full(len(keep), 1.3))
    return {
        "id": np.array([f"T{i:05d}" for i in keep]),
        "x": centre[:, 0],
        "y": centre[:, 1],
        "z": centre[:, 2],
        "dbh": stand.dbh_m[keep],
        "height": stand.height_m[keep],
        "lean_deg": stand.lean_deg[keep],
        "species": stand.species[keep],
    }


def segment_frames(stand: Stand) -> tuple[F64, F64, F64, F64]:
    """Unit axis, length and two unit vectors (u, v) across the axis of every stem segment.

    u is east projected off the axis, v = axis × u: the angle atan2(v·q, u·q) parametrises bark relief,
    so the ray caster and the truth residual use the same angles.
    """
    vec = stand.seg_p1_m - stand.seg_p0_m
    length = np.linalg.norm(vec, axis=1)
    axis = vec / length[:, None]
    east = np.array([1.0, 0.0, 0.0])
    u = east - (axis @ east)[:, None] * axis
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return axis, length, u, np.cross(axis, u)


def stem_surface_residual_m(stand: Stand, tree: NDArray[np.int64], points_m: F64) -> F64:
    """Signed distance of points from their tree's true (bark-relief) stem surface, outward positive.

    ``tree`` gives each point's tree index; points are local coordinates in the true frame.
    """
    tree = np.asarray(tree)
    axis, length, u, v = segment_frames(stand)
    # The segment of each point: the stem's segments are consecutive and ordered by height.
    first = np.searchsorted(stand.seg_tree, np.arange(len(stand.trees)))
    count = np.bincount(stand.seg_tree, minlength=len(stand.trees))
    h = points_m[:, 2] - stand.trees.base_z_m[tree]
    k = np.clip(np.floor((h + 0.3) / STEM_SEGMENT_M).astype(np.int64), 0, count[tree] - 1)
    seg = first[tree] + k
    q = points_m - stand.seg_p0_m[seg]
    s = np.einsum("ij,ij->i", q, axis[seg])
    q_perp = q - s[:, None] * axis[seg]
    theta = np.arctan2(np.einsum("ij,ij->i", q_perp, v[seg]), np.einsum("ij,ij->i", q_perp, u[seg]))
    r = stand.seg_r0_m[seg] + (stand.seg_r1_m[seg] - stand.seg_r0_m[seg]) * s / length[seg]
    rho = stand.trees.bark_relief_m(tree, theta, stand.seg_h0_m[seg] + s)
    return np.linalg.norm(q_perp, axis=1) - r - rho
