"""The stem column: bands of one pass stacked into one stem, a landmark with lean and taper that every
band fits exactly, band layouts from the config, the long passes of a spinning scanner cut in time."""

from __future__ import annotations

import numpy as np
import pytest

from forestslam.backend.association import stack_passes
from forestslam.backend.landmarks import circle_residuals
from forestslam.config import AssociationConfig, ObservationConfig, SliceConfig, StemConfig
from forestslam.errors import ConfigError
from forestslam.frontend.observations import build_observations
from forestslam.frontend.pass_circles import _cut_long_pass
from forestslam.frontend.slices import SlicePoints

LEAN = np.array([0.06, -0.03])  # centre shift per metre of height (3.4°, 1.7°)
TAPER = -0.008  # radius change per metre of height
BASE = np.array([4.0, 2.0])  # centre at 1.0 m above ground
R_BASE = 0.14


def stem_pass(a0_deg, a1_deg, t0, rng, shift=(0.0, 0.0), n=1800, z=(1.0, 4.0), duration_s=0.3):
    """One pass over a leaning, tapering stem on flat ground (z = height above ground), seen over an arc."""
    a = np.radians(rng.uniform(a0_deg, a1_deg, n))
    h = rng.uniform(*z, n)
    r = R_BASE + TAPER * (h - 1.0) + rng.normal(0, 0.002, n)
    c = BASE + np.outer(h - 1.0, LEAN) + np.asarray(shift)
    xyz = np.column_stack([c[:, 0] + r * np.cos(a), c[:, 1] + r * np.sin(a), h])
    return xyz, t0 + np.sort(rng.uniform(0, duration_s, n))


def column(parts) -> SlicePoints:
    xyz = np.concatenate([p[0] for p in parts])
    t = np.concatenate([p[1] for p in parts])
    return SlicePoints(xyz, t, xyz[:, 2].copy(), np.arange(len(xyz)))


def test_band_layout_follows_the_config():
    assert SliceConfig().correction_bands_m == ((1.0, 4.0),)
    assert SliceConfig(correction_band_m=0.5).correction_bands_m == tuple(
        (1.0 + 0.5 * i, 1.5 + 0.5 * i) for i in range(6)
    )
    assert SliceConfig(correction_min_m=3.0, correction_max_m=3.5, correction_band_m=0.5).correction_bands_m == (
        (3.0, 3.5),
    )
    # A remainder under half a band joins the top band; from half a band on it is a band of its own.
    assert SliceConfig(correction_max_m=4.2, correction_band_m=0.5).correction_bands_m[-1] == (3.5, 4.2)
    assert SliceConfig(correction_max_m=4.3, correction_band_m=0.5).correction_bands_m[-1] == (4.0, 4.3)
    with pytest.raises(ConfigError, match="correction_band_m"):
        SliceConfig(correction_band_m=3.5)


def test_every_band_of_a_pass_is_one_observation_on_the_leaning_axis():
    rng = np.random.default_rng(3)
    parts = [stem_pass(-160, 10, 100.0, rng), stem_pass(170, 340, 200.0, rng, shift=(0.3, 0.0))]
    bands = SliceConfig(correction_band_m=0.5).correction_bands_m
    obs = build_observations(column(parts), ObservationConfig(), StemConfig(), bands_m=bands)
    assert len(obs) == 12
    assert np.array_equal(np.sort(obs.band), np.repeat(np.arange(6), 2))
    assert [r["found"] for r in obs.per_band()] == [2] * 6
    for k in range(len(obs)):
        mid = np.mean(bands[obs.band[k]])
        assert obs.z_m[k] == pytest.approx(mid, abs=0.02)  # ground 0 + the band's middle (median of the points)
        shift = (0.3, 0.0) if obs.t_mid_s[k] > 150 else (0.0, 0.0)
        axis = BASE + (mid - 1.0) * LEAN + shift
        assert np.hypot(*(obs.centre_xy_m[k] - axis)) < 0.004
        assert obs.radius_m[k] == pytest.approx(R_BASE + TAPER * (mid - 1.0), abs=0.004)


def test_bands_of_one_pass_stack_and_carry_their_lean_to_one_height():
    rng = np.random.default_rng(4)
    parts = [
        stem_pass(-160, 10, 100.0, rng),
        stem_pass(170, 340, 200.0, rng, shift=(0.3, 0.0)),
        stem_pass(-160, 10, 100.0, rng, shift=(3.0, 0.0)),
    ]  # a neighbour seen in the first pass
    bands = SliceConfig(correction_band_m=0.5).correction_bands_m
    obs = build_observations(column(parts), ObservationConfig(), StemConfig(), bands_m=bands)
    middles = np.mean(bands, axis=1)
    st = stack_passes(
        obs.centre_xy_m,
        obs.z_m,
        obs.band,
        middles,
        obs.radius_m,
        obs.t_start_s,
        obs.t_end_s,
        AssociationConfig(),
        same_pass_gap_s=1.0,
    )
    assert len(st) == 3
    for s in range(3):
        members = np.flatnonzero(st.stack == s)
        assert len(members) == 6 and len(np.unique(obs.band[members])) == 6
    np.testing.assert_allclose(st.lean_xy, np.tile(LEAN, (3, 1)), atol=0.004)
    centres = st.centres(obs.centre_xy_m, obs.z_m)
    assert st.reference_height_m == pytest.approx(2.5)
    expected = {0.0: BASE + 1.5 * LEAN, 0.3: BASE + 1.5 * LEAN + [0.3, 0.0], 3.0: BASE + 1.5 * LEAN + [3.0, 0.0]}
    for c in centres:
        want = min(expected.values(), key=lambda e: np.hypot(*(e - c)))
        assert np.hypot(*(c - want)) < 0.003


def test_landmark_with_lean_and_taper_fits_every_band_exactly():
    rng = np.random.default_rng(5)
    xyz, _ = stem_pass(0, 360, 0.0, rng, n=500)
    xyz_exact = xyz.copy()
    h = xyz[:, 2]
    c = BASE + np.outer(h - 1.0, LEAN)
    a = np.arctan2(xyz[:, 1] - c[:, 1], xyz[:, 0] - c[:, 0])
    r = R_BASE + TAPER * (h - 1.0)
    xyz_exact[:, :2] = c + r[:, None] * np.column_stack([np.cos(a), np.sin(a)])
    z_ref = 2.5  # the landmark's reference height
    lm = np.array([*(BASE + 1.5 * LEAN), R_BASE + 1.5 * TAPER, *LEAN, TAPER])
    e, _, _ = circle_residuals(np.eye(3), np.zeros(3), lm, h - z_ref, xyz_exact, False)
    assert np.abs(e).max() < 1e-12
    # Without the taper term the top and bottom bands miss by the taper over 1.5 m.
    flat = lm.copy()
    flat[5] = 0.0
    e, _, _ = circle_residuals(np.eye(3), np.zeros(3), flat, h - z_ref, xyz_exact, False)
    assert np.abs(e).max() == pytest.approx(1.5 * abs(TAPER), rel=0.02)


def test_a_pass_seen_for_seconds_is_cut_into_pieces_of_at_most_max_span():
    t = np.sort(np.random.default_rng(6).uniform(10.0, 13.4, 400))
    pieces = _cut_long_pass(np.arange(400), t, 1.0, 10)
    assert len(pieces) == 4
    assert all(t[p].max() - t[p].min() <= 0.85 + 1e-9 for p in pieces)
    assert sum(len(p) for p in pieces) == 400
    assert len(_cut_long_pass(np.arange(400), t, 5.0, 10)) == 1
    short = _cut_long_pass(np.arange(25), t[:25], 0.01, 10)  # at most 25 // 10 pieces, none under 10 points
    assert 1 <= len(short) <= 2 and all(len(p) >= 10 for p in short)


def test_a_circle_seen_over_a_sliver_of_the_band_height_is_no_stem():
    rng = np.random.default_rng(7)
    # A 20 cm tall ring (a branch whorl's stubs, a shrub's rim) in the 3 m column, and a real stem.
    ring = stem_pass(-160, 10, 100.0, rng, n=600, z=(2.0, 2.2))
    stem = stem_pass(-160, 10, 100.0, rng, shift=(3.0, 0.0))
    obs = build_observations(column([ring, stem]), ObservationConfig(), StemConfig(), bands_m=((1.0, 4.0),))
    assert len(obs) == 1 and obs.centre_xy_m[0, 0] > 6.0
    # In a 0.5 m band the same ring spans enough of its band's height (0.2 m >= 0.25 x 0.5 m).
    obs = build_observations(column([ring]), ObservationConfig(), StemConfig(), bands_m=((1.9, 2.4),))
    assert len(obs) == 1
