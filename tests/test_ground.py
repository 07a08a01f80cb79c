"""Ground: the DTM of a steep synthetic slope with clutter against its exact heights, streaming, slices."""

from __future__ import annotations

import dataclasses
import doctest

import numpy as np
import pytest

import forestslam.frontend.ground as ground_module
from forestslam.config import GroundConfig, config_from_dict
from forestslam.errors import ConfigError
from forestslam.frontend.ground import DtmAccumulator, DtmRefiner, GroundModel
from forestslam.frontend.slices import SlicePoints, extract_slice

SLOPE_DEG = 25.0
SIZE_M = 24.0


def terrain_m(x, y):
    """A 25° plane (rising to the east) with bumps of 10 cm over 3–6 m: the exact ground."""
    return (
        np.tan(np.radians(SLOPE_DEG)) * x
        + 0.10 * np.sin(2 * np.pi * x / 6.0) * np.cos(2 * np.pi * y / 4.0)
        + 0.05 * np.sin(2 * np.pi * (x + y) / 3.0)
    )


def cluttered_slope(seed: int = 3):
    """Ground with 5 mm noise and holes, plus stems, shrubs and low branches above it; and labels."""
    rng = np.random.default_rng(seed)
    n = 120_000
    x, y = rng.uniform(0, SIZE_M, n), rng.uniform(0, SIZE_M, n)
    ground = np.column_stack([x, y, terrain_m(x, y) + rng.normal(0, 0.005, n)])
    parts, labels = [ground], [np.ones(n, dtype=int)]
    # Stems: vertical cylinders r = 0.1–0.25 m from the ground to 8 m.
    for cx, cy, r in rng.uniform([2, 2, 0.1], [SIZE_M - 2, SIZE_M - 2, 0.25], (12, 3)):
        m = 3000
        a, h = rng.uniform(0, 2 * np.pi, m), rng.uniform(0, 8, m)
        px, py = cx + r * np.cos(a), cy + r * np.sin(a)
        parts.append(np.column_stack([px, py, terrain_m(px, py) + h]))
        labels.append(np.full(m, 2))
    # Shrubs: dense blobs 0.2–1.2 m above ground, 0.5–1 m wide, with no ground returns under them.
    keep = np.ones(n, dtype=bool)
    for cx, cy, r in rng.uniform([2, 2, 0.25], [SIZE_M - 2, SIZE_M - 2, 0.5], (15, 3)):
        keep &= np.hypot(ground[:, 0] - cx, ground[:, 1] - cy) > r * 0.7
        m = 2000
        px, py = cx + rng.uniform(-r, r, m), cy + rng.uniform(-r, r, m)
        parts.append(np.column_stack([px, py, terrain_m(px, py) + rng.uniform(0.2, 1.2, m)]))
        labels.append(np.full(m, 5))
    # Low dead branches: thin horizontal lines 1.5–2.5 m above ground.
    for cx, cy, az in rng.uniform([2, 2, 0], [SIZE_M - 2, SIZE_M - 2, np.pi], (20, 3)):
        s = rng.uniform(0, 1.0, 200)
        px, py = cx + s * np.cos(az), cy + s * np.sin(az)
        parts.append(np.column_stack([px, py, np.full(200, terrain_m(cx, cy) + rng.uniform(1.5, 2.5))]))
        labels.append(np.full(200, 3))
    parts[0], labels[0] = ground[keep], labels[0][keep]
    xyz = np.concatenate(parts)
    lab = np.concatenate(labels)
    order = rng.permutation(len(xyz))
    return xyz[order], lab[order]


def test_doctests():
    assert doctest.testmod(ground_module).failed == 0


def build_dtm(chunks, cfg):
    """The front-end's two streamed passes over the chunks (a list, or a function returning a fresh
    iterator): ground candidates, then the refinement with every ground point."""
    fresh = chunks if callable(chunks) else (lambda: chunks)
    acc = DtmAccumulator(cfg)
    for xyz in fresh():
        acc.add(xyz)
    model = acc.finish()
    if cfg.refine_band_m <= 0:
        return model
    refiner = DtmRefiner(model, cfg)
    for xyz in fresh():
        refiner.add(xyz)
    return refiner.finish()


@pytest.fixture(scope="module")
def slope():
    return cluttered_slope()


@pytest.fixture(scope="module")
def model(slope):
    return build_dtm([slope[0]], GroundConfig())


def test_dtm_on_a_25_degree_slope_with_clutter_matches_the_exact_terrain(model):
    X, Y = model.node_xy_m()
    inside = (X > 1) & (X < SIZE_M - 1) & (Y > 1) & (Y < SIZE_M - 1)
    err = model.heights_m - terrain_m(X, Y)
    assert model.valid[inside].mean() > 0.95
    rmse = np.sqrt(np.mean(err[inside & model.valid] ** 2))
    assert rmse < 0.01, f"DTM RMSE {rmse:.4f} m on a {SLOPE_DEG}° slope"
    assert np.abs(np.mean(err[inside & model.valid])) < 0.005
    # Filled nodes (under shrubs) are interpolated, not lifted onto the shrubs.
    assert np.abs(err[inside]).max() < 0.10


def test_one_pass_dtm_is_looser_but_still_under_the_clutter(slope):
    one = build_dtm(iter([slope[0]]), GroundConfig(refine_band_m=0.0))
    X, Y = one.node_xy_m()
    inside = (X > 1) & (X < SIZE_M - 1) & (Y > 1) & (Y < SIZE_M - 1) & one.valid
    assert np.sqrt(np.mean((one.heights_m - terrain_m(X, Y))[inside] ** 2)) < 0.05


def test_streaming_dtm_equals_one_shot(slope):
    xyz = slope[0]
    cfg = GroundConfig()
    whole = build_dtm([xyz], cfg)
    cuts = np.sort(np.random.default_rng(0).choice(len(xyz), 7, replace=False))
    chunks = np.split(xyz, cuts)
    streamed = build_dtm(lambda: iter(chunks), cfg)
    assert (streamed.x0_m, streamed.y0_m, streamed.shape) == (whole.x0_m, whole.y0_m, whole.shape)
    np.testing.assert_array_equal(streamed.valid, whole.valid)
    # Sums of the refinement pass are added in another order: equal to rounding.
    np.testing.assert_allclose(streamed.heights_m, whole.heights_m, rtol=0, atol=1e-9)
    # The first pass alone keeps exactly the same candidates whatever the chunking.
    acc_a, acc_b = DtmAccumulator(cfg), DtmAccumulator(cfg)
    acc_a.add(xyz)
    for c in chunks:
        acc_b.add(c)
    np.testing.assert_array_equal(acc_a.finish().heights_m, acc_b.finish().heights_m)


def test_a_dtm_from_no_points_is_refused():
    with pytest.raises(ValueError, match="no points"):
        DtmAccumulator().finish()


def test_height_at_is_bilinear_between_nodes_and_clamped_outside():
    h = np.array([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]])
    m = GroundModel(10.0, 20.0, 0.5, h, np.ones_like(h, bool))
    # Nodes sit at cell centres: (10.25, 20.25) is node (0, 0).
    np.testing.assert_allclose(
        m.height_at(np.array([10.25, 10.5, 10.75]), np.array([20.25, 20.5, 20.75])), [0.0, 2.0, 4.0]
    )
    np.testing.assert_allclose(m.height_at(np.array([0.0, 99.0]), np.array([0.0, 99.0])), [0.0, 5.0])
    xyz = np.array([[10.5, 20.5, 7.0]])
    np.testing.assert_allclose(m.height_above_ground(xyz), [5.0])
    with pytest.raises(ValueError, match="finite"):
        GroundModel(0.0, 0.0, 1.0, np.array([[np.nan]]), np.ones((1, 1), bool))


def test_extract_slice_selects_the_band_and_keeps_source_indices(slope, model):
    xyz, label = slope
    t = np.arange(len(xyz), dtype=np.float64) * 1e-3
    sl = extract_slice(xyz[1000:], t[1000:], model, 1.0, 1.6, start=1000)
    hag = model.height_above_ground(xyz)
    in_band = np.flatnonzero((hag >= 1.0) & (hag < 1.6))
    expected = in_band[in_band >= 1000]
    np.testing.assert_array_equal(sl.index, expected)
    np.testing.assert_array_equal(sl.gps_time_s, t[expected])
    assert np.all((sl.height_above_ground_m >= 1.0) & (sl.height_above_ground_m < 1.6))
    both = SlicePoints.concatenate([sl, extract_slice(xyz[:1000], None, model, 1.0, 1.6)])
    assert both.gps_time_s is None and len(both) == len(in_band)
    np.testing.assert_array_equal(np.sort(both.index), in_band)
    with pytest.raises(ValueError, match="below"):
        extract_slice(xyz, None, model, 2.0, 1.0)


@pytest.mark.parametrize(
    "section, values, message",
    [
        ("ground", {"cell_m": 1.0, "coarse_cell_m": 0.5}, "coarse_cell_m"),
        ("ground", {"final_window_m": 0.2}, "final_window_m"),
        ("ground", {"tolerance_m": 0.0}, "ground.tolerance_m"),
        ("ground", {"window_cells": 0}, "ground.window_cells"),
        ("ground", {"refine_band_m": -0.1}, "ground.refine_band_m"),
        ("slices", {"dbh_min_m": 1.4}, "breast height"),
        ("slices", {"correction_min_m": 3.5}, "correction_min_m"),
    ],
)
def test_config_rejects_bad_ground_and_slice_keys(section, values, message):
    with pytest.raises(ConfigError, match=message):
        config_from_dict({section: values})


def test_config_defaults_round_trip():
    cfg = config_from_dict({"ground": {"cell_m": 0.25}})
    assert cfg.ground.cell_m == 0.25 and dataclasses.replace(cfg.ground, cell_m=0.5) == GroundConfig()
