"""A 2D profiling laser scanner, ray-cast analytically against the plot.

Every beam is intersected with the terrain heightfield, the stems (chains of truncated cones with bark
relief), branches (cylinders), and crowns and shrubs (turbid spheroids: the beam stops inside after an
exponential free path, Beer–Lambert). The nearest hit wins, so everything occludes. A 2D grid over the
plot holds the primitives; each beam walks it cell by cell (Amanatides–Woo) and stops at the first cell
whose far edge is beyond its best hit. Random draws come from a hash of (seed, beam, object), so
results do not depend on threading or chunking.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numba as nb
import numpy as np
from numpy.typing import NDArray

from .forest import Stand, Terrain, segment_frames

F64 = NDArray[np.float64]

# Hit kinds, also written as the `truth_class` extra dimension.
NONE, GROUND, STEM, BRANCH, FOLIAGE, SHRUB = 0, 1, 2, 3, 4, 5
KIND_NAMES = {GROUND: "ground", STEM: "stem", BRANCH: "branch", FOLIAGE: "foliage", SHRUB: "shrub"}
GRID_CELL_M = 1.0
MIN_RETURN_SEPARATION_M = 0.5
_K_STEM, _K_BRANCH, _K_VOLUME = 0, 1, 2


@dataclass(frozen=True)
class RayScene:
    """Flat arrays of the plot, laid out for the numba kernel."""

    grid: tuple  # (x0, y0, cell, nx, ny, cell_start, item_kind, item_index)
    terrain: tuple  # (x0, y0, cell, heights, max_slope, max_height)
    stems: tuple  # (p0, axis, length, r0, r1, tree, h0, u, v)
    bark: tuple  # (amp, freq, phase) per tree
    branches: tuple  # (p0, axis, length, radius, tree)
    volumes: tuple  # (centre, radii, extinction, tree)


def build_ray_scene(stand: Stand, terrain: Terrain, bounds_m: tuple[float, float, float, float]) -> RayScene:
    """Index the stand's primitives on a 2D grid and pack everything for :func:`cast_beams`."""
    xmin, ymin, xmax, ymax = bounds_m
    nx, ny = int(np.ceil((xmax - xmin) / GRID_CELL_M)), int(np.ceil((ymax - ymin) / GRID_CELL_M))
    seg_axis, seg_len, su, sv = segment_frames(stand)
    br_vec = stand.branch_p1_m - stand.branch_p0_m
    br_len = np.linalg.norm(br_vec, axis=1)
    br_axis = br_vec / np.maximum(br_len, 1e-12)[:, None]
    bark_max = np.abs(stand.trees.bark_amp_m).sum(axis=1)
    pad_s = np.maximum(stand.seg_r0_m, stand.seg_r1_m) + bark_max[stand.seg_tree]
    lo = [
        np.minimum(stand.seg_p0_m[:, :2], stand.seg_p1_m[:, :2]) - pad_s[:, None],
        np.minimum(stand.branch_p0_m[:, :2], stand.branch_p1_m[:, :2]) - stand.branch_r_m[:, None],
        stand.volume_centre_m[:, :2] - stand.volume_radii_m[:, :1],
    ]
    hi = [
        np.maximum(stand.seg_p0_m[:, :2], stand.seg_p1_m[:, :2]) + pad_s[:, None],
        np.maximum(stand.branch_p0_m[:, :2], stand.branch_p1_m[:, :2]) + stand.branch_r_m[:, None],
        stand.volume_centre_m[:, :2] + stand.volume_radii_m[:, :1],
    ]
    kinds = np.concatenate([np.full(len(a), k, np.int8) for k, a in enumerate(lo)])
    index = np.concatenate([np.arange(len(a)) for a in lo]).astype(np.int64)
    lo_all, hi_all = np.concatenate(lo), np.concatenate(hi)
    ix0 = np.clip(((lo_all[:, 0] - xmin) / GRID_CELL_M).astype(np.int64), 0, nx - 1)
    ix1 = np.clip(((hi_all[:, 0] - xmin) / GRID_CELL_M).astype(np.int64), 0, nx - 1)
    iy0 = np.clip(((lo_all[:, 1] - ymin) / GRID_CELL_M).astype(np.int64), 0, ny - 1)
    iy1 = np.clip(((hi_all[:, 1] - ymin) / GRID_CELL_M).astype(np.int64), 0, ny - 1)
    cell_start, item_kind, item_index = _fill_grid(nx, ny, ix0, ix1, iy0, iy1, kinds, index)
    h = terrain.heights_m
    slope = max(np.abs(np.diff(h, axis=0)).max(initial=0), np.abs(np.diff(h, axis=1)).max(initial=0)) / terrain.cell_m
    return RayScene(
        grid=(xmin, ymin, GRID_CELL_M, nx, ny, cell_start, item_kind, item_index),
        terrain=(
            terrain.x0_m,
            terrain.y0_m,
            terrain.cell_m,
            np.ascontiguousarray(h),
            1.5 * slope + 0.05,
            float(h.max()),
        ),
        stems=(
            stand.seg_p0_m,
            seg_axis,
            seg_len,
            stand.seg_r0_m,
            stand.seg_r1_m,
            stand.seg_tree,
            stand.seg_h0_m,
            su,
            sv,
        ),
        bark=(stand.trees.bark_amp_m, np.ascontiguousarray(stand.trees.bark_freq), stand.trees.bark_phase),
        branches=(stand.branch_p0_m, br_axis, br_len, stand.branch_r_m, stand.branch_tree),
        volumes=(stand.volume_centre_m, stand.volume_radii_m, stand.volume_extinction_per_m, stand.volume_tree),
    )


@nb.njit(cache=True)
def _fill_grid(nx, ny, ix0, ix1, iy0, iy1, kinds, index):
    counts = np.zeros(nx * ny + 1, np.int64)
    for i in range(len(kinds)):
        for iy in range(iy0[i], iy1[i] + 1):
            for ix in range(ix0[i], ix1[i] + 1):
                counts[iy * nx + ix + 1] += 1
    start = np.cumsum(counts)
    fill = start[:-1].copy()
    item_kind = np.empty(start[-1], np.int8)
    item_index = np.empty(start[-1], np.int64)
    for i in range(len(kinds)):
        for iy in range(iy0[i], iy1[i] + 1):
            for ix in range(ix0[i], ix1[i] + 1):
                c = iy * nx + ix
                item_kind[fill[c]] = kinds[i]
                item_index[fill[c]] = index[i]
                fill[c] += 1
    return start, item_kind, item_index


# --- deterministic random numbers ---------------------------------------------------------------
@nb.njit(inline="always")
def _mix(z):
    z = z + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@nb.njit(inline="always")
def _uniform(seed, a, b, c):
    h = _mix(np.uint64(seed) ^ _mix(np.uint64(a) ^ _mix(np.uint64(b) * np.uint64(1000003) + np.uint64(c))))
    return ((h >> np.uint64(11)) + 0.5) * (1.0 / 9007199254740992.0)


# --- primitive intersections --------------------------------------------------------------------
@nb.njit(inline="always")
def _cone_hit(ox, oy, oz, dx, dy, dz, px, py, pz, ax, ay, az, length, r0, k, t_min):
    """First t > t_min where the ray meets the lateral surface r(s) = r0 + k·s, 0 ≤ s ≤ length."""
    qx, qy, qz = ox - px, oy - py, oz - pz
    qa = qx * ax + qy * ay + qz * az
    da = dx * ax + dy * ay + dz * az
    qpx, qpy, qpz = qx - qa * ax, qy - qa * ay, qz - qa * az
    dpx, dpy, dpz = dx - da * ax, dy - da * ay, dz - da * az
    rq = r0 + k * qa
    A = dpx * dpx + dpy * dpy + dpz * dpz - k * k * da * da
    if A <= 1e-12:
        return np.inf, 0.0
    B = 2.0 * (qpx * dpx + qpy * dpy + qpz * dpz - k * da * rq)
    C = qpx * qpx + qpy * qpy + qpz * qpz - rq * rq
    disc = B * B - 4.0 * A * C
    if disc < 0.0:
        return np.inf, 0.0
    t = (-B - np.sqrt(disc)) / (2.0 * A)
    if t <= t_min:
        return np.inf, 0.0
    s = qa + t * da
    if s < 0.0 or s > length:
        return np.inf, 0.0
    return t, s


@nb.njit(inline="always")
def _spheroid_span(ox, oy, oz, dx, dy, dz, cx, cy, cz, a, c):
    """Entry and exit t of the ray through a vertical spheroid (semi-axes a, a, c)."""
    f = a / c
    qx, qy, qz = ox - cx, oy - cy, (oz - cz) * f
    ez = dz * f
    A = dx * dx + dy * dy + ez * ez
    B = 2.0 * (qx * dx + qy * dy + qz * ez)
    C = qx * qx + qy * qy + qz * qz - a * a
    disc = B * B - 4.0 * A * C
    if disc <= 0.0:
        return np.inf, -np.inf
    sq = np.sqrt(disc)
    return (-B - sq) / (2.0 * A), (-B + sq) / (2.0 * A)


@nb.njit(inline="always")
def _bark(amp, freq, phase, tree, theta, s):
    rho = 0.0
    for j in range(amp.shape[1]):
        rho += amp[tree, j] * np.sin(freq[tree, j, 0] * theta + freq[tree, j, 1] * s + phase[tree, j])
    return rho


@nb.njit(inline="always")
def _terrain_h(tx0, ty0, tcell, th, x, y):
    ny, nx = th.shape
    fx = min(max((x - tx0) / tcell, 0.0), nx - 1.000001)
    fy = min(max((y - ty0) / tcell, 0.0), ny - 1.000001)
    ix, iy = int(fx), int(fy)
    wx, wy = fx - ix, fy - iy
    return (th[iy, ix] * (1 - wx) + th[iy, ix + 1] * wx) * (1 - wy) + (
        th[iy + 1, ix] * (1 - wx) + th[iy + 1, ix + 1] * wx
    ) * wy


@nb.njit
def _terrain_hit(ox, oy, oz, dx, dy, dz, t_min, t_max, terrain):
    tx0, ty0, tcell, th, max_slope, max_h = terrain
    rate = abs(dz) + max_slope * np.sqrt(dx * dx + dy * dy)
    t = t_min
    prev_t = t
    while t < t_max:
        z = oz + t * dz
        if dz >= 0.0 and z > max_h:
            return np.inf
        g = z - _terrain_h(tx0, ty0, tcell, th, ox + t * dx, oy + t * dy)
        if g <= 0.0:
            lo, hi = prev_t, t
            for _ in range(30):
                mid = 0.5 * (lo + hi)
                if oz + mid * dz - _terrain_h(tx0, ty0, tcell, th, ox + mid * dx, oy + mid * dy) > 0.0:
                    lo = mid
                else:
                    hi = mid
            return hi
        prev_t = t
        t += max(0.9 * g / rate, 0.02)
    return np.inf


@nb.njit
def _nearest_hit(ox, oy, oz, dx, dy, dz, t_min, t_max, seed, beam, salt, grid, terrain, stems, bark, branches, volumes):
    """(t, kind, object, cos_incidence) of the nearest hit beyond t_min, or (inf, NONE, -1, 0)."""
    gx0, gy0, gcell, nx, ny, cell_start, item_kind, item_index = grid
    sp0, sax, slen, sr0, sr1, stree, sh0, su, sv = stems
    bamp, bfreq, bphase = bark
    bp0, bax, blen, brad, btree = branches
    vc, vr, vext, vtree = volumes

    best_t = _terrain_hit(ox, oy, oz, dx, dy, dz, t_min, t_max, terrain)
    best_kind, best_obj = (GROUND, -1) if best_t < np.inf else (NONE, -1)
    best_cos = 0.0
    if best_kind == GROUND:
        x, y = ox + best_t * dx, oy + best_t * dy
        tx0, ty0, tcell, th, _, _ = terrain
        e = 0.25
        hx = (_terrain_h(tx0, ty0, tcell, th, x + e, y) - _terrain_h(tx0, ty0, tcell, th, x - e, y)) / (2 * e)
        hy = (_terrain_h(tx0, ty0, tcell, th, x, y + e) - _terrain_h(tx0, ty0, tcell, th, x, y - e)) / (2 * e)
        best_cos = abs(-hx * dx - hy * dy + dz) / np.sqrt(hx * hx + hy * hy + 1.0)

    # 2D DDA over the grid, from t_min on.
    t_lim = min(best_t, t_max)
    x, y = ox + t_min * dx, oy + t_min * dy
    cx = int(np.floor((x - gx0) / gcell))
    cy = int(np.floor((y - gy0) / gcell))
    step_x = 1 if dx > 0 else -1
    step_y = 1 if dy > 0 else -1
    inv_dx = 1.0 / dx if abs(dx) > 1e-12 else np.inf
    inv_dy = 1.0 / dy if abs(dy) > 1e-12 else np.inf
    next_x = gx0 + (cx + (1 if dx > 0 else 0)) * gcell
    next_y = gy0 + (cy + (1 if dy > 0 else 0)) * gcell
    t_next_x = (next_x - ox) * inv_dx if inv_dx != np.inf else np.inf
    t_next_y = (next_y - oy) * inv_dy if inv_dy != np.inf else np.inf
    t_delta_x = gcell * abs(inv_dx) if inv_dx != np.inf else np.inf
    t_delta_y = gcell * abs(inv_dy) if inv_dy != np.inf else np.inf
    t_cell = t_min
    while t_cell < t_lim:
        t_exit = min(t_next_x, t_next_y)
        if 0 <= cx < nx and 0 <= cy < ny:
            c = cy * nx + cx
            for it in range(cell_start[c], cell_start[c + 1]):
                kind = item_kind[it]
                i = item_index[it]
                if kind == _K_STEM:
                    k = (sr1[i] - sr0[i]) / slen[i]
                    rho = 0.0
                    t = np.inf
                    for _ in range(3):  # fixed point: smooth cone, then cone offset by the bark relief there
                        t, s = _cone_hit(
                            ox,
                            oy,
                            oz,
                            dx,
                            dy,
                            dz,
                            sp0[i, 0],
                            sp0[i, 1],
                            sp0[i, 2],
                            sax[i, 0],
                            sax[i, 1],
                            sax[i, 2],
                            slen[i],
                            sr0[i] + rho,
                            k,
                            t_min,
                        )
                        if t == np.inf:
                            break
                        px = ox + t * dx - sp0[i, 0]
                        py = oy + t * dy - sp0[i, 1]
                        pz = oz + t * dz - sp0[i, 2]
                        theta = np.arctan2(
                            px * sv[i, 0] + py * sv[i, 1] + pz * sv[i, 2], px * su[i, 0] + py * su[i, 1] + pz * su[i, 2]
                        )
                        rho = _bark(bamp, bfreq, bphase, stree[i], theta, sh0[i] + s)
                    if t < best_t:
                        px = ox + t * dx - sp0[i, 0]
                        py = oy + t * dy - sp0[i, 1]
                        pz = oz + t * dz - sp0[i, 2]
                        pa = px * sax[i, 0] + py * sax[i, 1] + pz * sax[i, 2]
                        nxv, nyv, nzv = px - pa * sax[i, 0], py - pa * sax[i, 1], pz - pa * sax[i, 2]
                        nn = np.sqrt(nxv * nxv + nyv * nyv + nzv * nzv) + 1e-12
                        best_t, best_kind, best_obj = t, STEM, stree[i]
                        best_cos = abs(nxv * dx + nyv * dy + nzv * dz) / nn
                elif kind == _K_BRANCH:
                    t, s = _cone_hit(
                        ox,
                        oy,
                        oz,
                        dx,
                        dy,
                        dz,
                        bp0[i, 0],
                        bp0[i, 1],
                        bp0[i, 2],
                        bax[i, 0],
                        bax[i, 1],
                        bax[i, 2],
                        blen[i],
                        brad[i],
                        0.0,
                        t_min,
                    )
                    if t < best_t:
                        best_t, best_kind, best_obj = t, BRANCH, btree[i]
                        best_cos = 0.6
                else:
                    t_in, t_out = _spheroid_span(
                        ox, oy, oz, dx, dy, dz, vc[i, 0], vc[i, 1], vc[i, 2], vr[i, 0], vr[i, 1]
                    )
                    t_in = max(t_in, t_min)
                    if t_in < t_out and t_in < best_t:
                        u = _uniform(seed, beam, i, salt)
                        t = t_in - np.log(u) / vext[i]
                        if t < t_out and t < best_t:
                            best_t, best_obj = t, vtree[i]
                            best_kind = FOLIAGE if vtree[i] >= 0 else SHRUB
                            best_cos = _uniform(seed, beam, i, salt + 7)
        if best_t <= t_exit:
            break
        if t_next_x < t_next_y:
            cx += step_x
            t_cell = t_next_x
            t_next_x += t_delta_x
        else:
            cy += step_y
            t_cell = t_next_y
            t_next_y += t_delta_y
        if (cx < -1 and step_x < 0) or (cx > nx and step_x > 0) or (cy < -1 and step_y < 0) or (cy > ny and step_y > 0):
            break
    if best_t > t_max:
        return np.inf, NONE, -1, 0.0
    return best_t, best_kind, best_obj, best_cos


# numba tries TBB first and warns when the installed TBB is older than it needs (a NumbaWarning in the
# middle of `simulate`); OpenMP and numba's own work queue run the ray caster as well. A priority the user
# set in NUMBA_THREADING_LAYER_PRIORITY is kept.
if "NUMBA_THREADING_LAYER_PRIORITY" not in os.environ:
    nb.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]  # type: ignore[attr-defined]  # set from env at import


@nb.njit(parallel=True, cache=True)
def _cast(
    origins,
    dirs,
    beam_ids,
    seed,
    min_range,
    max_range,
    noise_sigma,
    p_second,
    grid,
    terrain,
    stems,
    bark,
    branches,
    volumes,
):
    n = origins.shape[0]
    rng_out = np.full((n, 2), np.nan)
    kind_out = np.zeros((n, 2), np.uint8)
    obj_out = np.full((n, 2), -1, np.int64)
    cos_out = np.zeros((n, 2))
    for b in nb.prange(n):
        ox, oy, oz = origins[b, 0], origins[b, 1], origins[b, 2]
        dx, dy, dz = dirs[b, 0], dirs[b, 1], dirs[b, 2]
        beam = beam_ids[b]
        t_start = min_range
        for r in range(2):
            t, kind, obj, cosi = _nearest_hit(
                ox,
                oy,
                oz,
                dx,
                dy,
                dz,
                t_start,
                max_range,
                seed,
                beam,
                r * 101,
                grid,
                terrain,
                stems,
                bark,
                branches,
                volumes,
            )
            if kind == NONE:
                break
            u1 = _uniform(seed, beam, r, 991)
            u2 = _uniform(seed, beam, r, 992)
            noise = noise_sigma * np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)
            rng_out[b, r] = t + noise
            kind_out[b, r] = kind
            obj_out[b, r] = obj
            cos_out[b, r] = cosi
            if not (kind == FOLIAGE or kind == SHRUB) or _uniform(seed, beam, r, 993) > p_second:
                break
            t_start = t + MIN_RETURN_SEPARATION_M
    return rng_out, kind_out, obj_out, cos_out


def cast_beams(
    scene: RayScene,
    origins: F64,
    dirs: F64,
    beam_ids: NDArray[np.int64],
    *,
    seed: int,
    min_range_m: float,
    max_range_m: float,
    range_noise_m: float,
    second_return_probability: float,
):
    """Ray-cast beams (unit directions). Returns per beam and return slot (n, 2): measured range (NaN if
    none), hit kind, object (tree index or -1) and |cos| of the incidence angle."""
    return _cast(
        np.ascontiguousarray(origins),
        np.ascontiguousarray(dirs),
        np.ascontiguousarray(beam_ids),
        np.uint64(seed),
        min_range_m,
        max_range_m,
        range_noise_m,
        second_return_probability,
        scene.grid,
        scene.terrain,
        scene.stems,
        scene.bark,
        scene.branches,
        scene.volumes,
    )
