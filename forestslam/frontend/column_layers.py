"""Steps 1 and 2 of :mod:`.column`: circles in the layers of the stem column, linked up the stem.

The column's stem-surface points are cut into 0.5 m layers above ground and circles are fitted in each
(:func:`layer_circles`: a few per cluster of a layer, one after the other); circles that are one stem,
mutually nearest in neighbouring layers with centres within a lean's reach and radii alike, are linked
into chains (:func:`link_layers`), and each chain gives the axis its cylinder starts from
(:func:`chain_axis`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..config import SliceConfig, StemConfig
from ..geometry.circles import MAX_TILT, fit_circle
from ..geometry.clusters import cluster_xy
from .slices import SlicePoints

__all__ = ["CHAIN_AGREE", "CIRCULAR_RMSE", "LAYER_M", "MIN_LAYERS", "chain_axis", "layer_circles", "link_layers"]

LAYER_M = 0.5  # the column is cut into layers of this height above the ground
_LAYER_MIN_POINTS = 10  # fewest inliers of a layer circle
_LAYER_MIN_ARC = 0.15  # smallest arc of a layer circle (the whole stem must still cover min_arc_fraction)
_LINK_M = 0.03  # layer circles are one stem when their centres lie this close, plus MAX_TILT per metre apart
MIN_LAYERS = 3  # a stem shows in this many layers (>= 1.5 m of stem): a chain, and a column stem's inliers
CIRCULAR_RMSE = 0.5  # a column circle's RMSE is at most this fraction of the inlier threshold: a circle
# through the arcs of two neighbouring stems, or a shrub's edge, fits worse
CHAIN_AGREE = 0.25  # radii alike: within this fraction (or 2 cm), linked circles and a cylinder and its chain
_MAX_STEMS_PER_CLUSTER = 3  # circles tried per cluster of a layer, one after the other


def layer_circles(
    pts: SlicePoints,
    cfg: StemConfig,
    slices: SliceConfig,
    radius_range: tuple[float, float],
    rng: np.random.Generator,
    threshold_m: float,
) -> list[tuple[int, NDArray[np.float64], float, int]]:
    """(layer, centre at the layer's middle, radius, inliers) of the circles in each layer of the column."""
    hag = pts.height_above_ground_m
    layer = np.floor((hag - slices.dbh_min_m) / LAYER_M).astype(np.int64)
    fit_args: dict[str, Any] = dict(
        threshold_m=threshold_m,
        iterations=cfg.ransac_iterations,
        radius_range_m=radius_range,
        bin_deg=cfg.arc_bin_deg,
        adaptive_threshold=False,
        rng=rng,
    )
    out = []
    for k in np.unique(layer[layer >= 0]):
        idx = np.flatnonzero(layer == k)
        middle = slices.dbh_min_m + (k + 0.5) * LAYER_M
        xy, h = pts.xyz_m[idx, :2], hag[idx] - middle
        labels = cluster_xy(xy, cfg.cluster_eps_m, cfg.cluster_min_samples)
        pending = [(np.flatnonzero(labels == lab), False) for lab in np.unique(labels[labels >= 0])]
        while pending:
            members, was_split = pending.pop()
            # Circles one after the other; a cluster giving no circle is split at half the eps once:
            # neighbouring stems a few centimetres apart merge, and one circle drawn through both fails.
            remaining, found = members, 0
            for _ in range(_MAX_STEMS_PER_CLUSTER):
                if len(remaining) < _LAYER_MIN_POINTS:
                    break
                fit = fit_circle(xy[remaining], height_m=h[remaining], **fit_args)
                if fit is None or not (
                    fit.n_inliers >= _LAYER_MIN_POINTS
                    and fit.arc_fraction >= _LAYER_MIN_ARC
                    and fit.rmse_m <= CIRCULAR_RMSE * fit.threshold_m
                    and fit.inside_fraction <= cfg.max_inside_fraction
                    and cfg.min_diameter_m / 2 <= 2 * fit.radius_m <= cfg.max_diameter_m
                ):
                    break
                out.append((int(k), fit.centre_xy_m, fit.radius_m, fit.n_inliers))
                found += 1
                shift = np.outer(h[remaining], fit.tilt_xy)
                resid = np.hypot(*(xy[remaining] - fit.centre_xy_m - shift).T) - fit.radius_m
                remaining = remaining[resid > fit.threshold_m]
            if found == 0 and not was_split and len(members) >= 2 * _LAYER_MIN_POINTS:
                sub = cluster_xy(xy[members], cfg.cluster_eps_m / 2, cfg.cluster_min_samples)
                if len(np.unique(sub[sub >= 0])) > 1:
                    pending.extend((members[sub == lab], True) for lab in np.unique(sub[sub >= 0]))
    return out


def link_layers(circles: list[tuple[int, NDArray[np.float64], float, int]]) -> list[list[int]]:
    """Chains of layer circles that are one stem: mutually nearest in neighbouring layers (one layer
    may be skipped), centres within the largest lean's reach, radii alike; >= MIN_LAYERS layers."""
    n = len(circles)
    if n == 0:
        return []
    layer = np.array([c[0] for c in circles])
    centre = np.array([c[1] for c in circles])
    radius = np.array([c[2] for c in circles])
    parent = np.arange(n)

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    def nearest(i, target_layer):
        cand = np.flatnonzero(layer == target_layer)
        if len(cand) == 0:
            return -1
        d = np.hypot(*(centre[cand] - centre[i]).T)
        gate = _LINK_M + MAX_TILT * abs(target_layer - layer[i]) * LAYER_M
        alike = np.abs(radius[cand] - radius[i]) <= np.maximum(0.02, CHAIN_AGREE * np.maximum(radius[cand], radius[i]))
        ok = (d <= gate) & alike
        return int(cand[ok][np.argmin(d[ok])]) if ok.any() else -1

    for i in range(n):
        for step in (1, 2):
            j = nearest(i, layer[i] + step)
            if j >= 0 and nearest(j, layer[i]) == i:
                parent[root(i)] = root(j)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(root(i), []).append(i)
    return [g for g in groups.values() if len(np.unique(layer[g])) >= MIN_LAYERS]


def chain_axis(
    circles: list[tuple[int, NDArray[np.float64], float, int]], base_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], float, float]:
    """Centre at 1.3 m above ground, tilt, radius and its height above 1.3 m of a chain of layer circles
    (weighted by inliers); layer k's middle lies ``base_m + (k + 0.5)·LAYER_M`` above ground."""
    h = np.array([base_m + LAYER_M * (c[0] + 0.5) - 1.3 for c in circles])
    c = np.array([c[1] for c in circles])
    w = np.array([c[3] for c in circles], dtype=np.float64)
    sw = np.sqrt(w)
    coef, *_ = np.linalg.lstsq(np.column_stack([np.ones(len(h)), h]) * sw[:, None], c * sw[:, None], rcond=None)
    return coef[0], coef[1], float(np.median([c[2] for c in circles])), float(np.average(h, weights=w))
