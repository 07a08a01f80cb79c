"""Association: right partners in sparse stands, never two neighbours merged in dense ones."""

import numpy as np
import pytest

from forestslam.backend.association import AMBIGUOUS, INCONSISTENT, UNMATCHED, associate, consensus_shifts
from forestslam.config import AssociationConfig


def _two_passes(trees_xy, radius, offset_a, offset_b, rng, noise=0.01):
    """Each tree seen on pass A (t 0-10 s) and pass B (t 50-60 s), each pass shifted by its drift."""
    n = len(trees_xy)
    centres = np.concatenate([trees_xy + offset_a, trees_xy + offset_b]) + rng.normal(0, noise, (2 * n, 2))
    radii = np.concatenate([radius, radius]) + rng.normal(0, 0.01, 2 * n)
    t0 = np.concatenate([np.linspace(0, 10, n), 50 + np.linspace(0, 10, n)])
    truth = np.concatenate([np.arange(n), np.arange(n)])
    return centres, radii, t0, t0 + 0.2, truth


def _landmarks_are_pure(label, truth):
    for k in np.unique(label[label >= 0]):
        assert len(set(truth[label == k])) == 1, f"landmark {k} merges trees {set(truth[label == k])}"


def test_sparse_stand_all_pairs_found():
    rng = np.random.default_rng(0)
    trees = np.column_stack([np.arange(10) * 3.0, np.zeros(10)])
    c, r, t0, t1, truth = _two_passes(trees, np.full(10, 0.12), [0.0, 0.0], [0.35, -0.25], rng)
    a = associate(c, r, t0, t1, 0.8, AssociationConfig())
    _landmarks_are_pure(a.landmark, truth)
    assert a.counts() == {"used": 20, "unmatched": 0, "ambiguous": 0, "inconsistent": 0, "landmarks": 10}


def test_dense_stand_never_merges_neighbours():
    # 1200 stems/ha-like spacing (~0.9-1.5 m) with a pass-to-pass offset of 0.5 m: many cases are
    # ambiguous. Whatever is associated must be right; the rest is left out, not guessed.
    rng = np.random.default_rng(1)
    xy = []
    while len(xy) < 60:
        p = rng.uniform(0, 9, 2)
        if all(np.hypot(*(p - q)) > 0.9 for q in xy):
            xy.append(p)
    trees = np.array(xy)
    c, r, t0, t1, truth = _two_passes(trees, rng.uniform(0.08, 0.2, 60), [0.0, 0.0], [0.5, 0.0], rng)
    a = associate(c, r, t0, t1, 0.8, AssociationConfig())
    _landmarks_are_pure(a.landmark, truth)
    assert np.any(a.landmark == AMBIGUOUS)
    assert a.counts()["used"] > 0


def test_one_pass_never_sees_a_tree_twice():
    c = np.array([[0.0, 0.0], [0.2, 0.0]])
    a = associate(c, np.array([0.1, 0.1]), np.array([0.0, 0.1]), np.array([0.3, 0.4]), 0.8, AssociationConfig())
    assert list(a.landmark) == [UNMATCHED, UNMATCHED]


@pytest.mark.parametrize("r_b, joined", [(0.14, True), (0.30, False)])
def test_radius_gate(r_b, joined):
    c = np.array([[0.0, 0.0], [0.3, 0.0]])
    a = associate(c, np.array([0.10, r_b]), np.array([0.0, 50.0]), np.array([0.2, 50.2]), 0.8, AssociationConfig())
    assert (a.landmark[0] >= 0 and a.landmark[0] == a.landmark[1]) == joined


def test_empty_input():
    a = associate(np.empty((0, 2)), np.empty(0), np.empty(0), np.empty(0), 0.8, AssociationConfig())
    assert a.counts()["landmarks"] == 0


def _dense_stand(rng, n=80, size=11.0, spacing=0.9):
    xy = []
    while len(xy) < n:
        p = rng.uniform(0, size, 2)
        if all(np.hypot(*(p - q)) > spacing for q in xy):
            xy.append(p)
    return np.array(xy)


def test_pair_disagreeing_with_its_neighbours_offsets_is_left_out():
    # Passes offset by (0.3, 0) everywhere; one tree's second observation sits 0.35 m off that
    # (where a neighbour would be): its offset disagrees with the pairs seen at the same times.
    rng = np.random.default_rng(2)
    trees = np.column_stack([np.arange(8) * 2.5, np.zeros(8)])
    c, r, t0, t1, truth = _two_passes(trees, np.full(8, 0.12), [0.0, 0.0], [0.3, 0.0], rng, noise=0.005)
    t0[8:] = 50 + np.linspace(0, 4, 8)  # pass B over all eight trees within 4 s
    t0[:8] = np.linspace(0, 4, 8)
    t1 = t0 + 0.2
    c[8 + 3] += [0.0, 0.35]
    a = associate(c, r, t0, t1, 0.8, AssociationConfig())
    assert a.landmark[8 + 3] == INCONSISTENT
    assert a.counts()["used"] == 14


def test_consensus_finds_drift_larger_than_the_spacing_of_neighbours():
    """A 1.1 m drift in a stand 0.9-1.5 m apart: nearest centres pick neighbours; the consensus of
    the offsets over each stretch finds the drift, and the association becomes right."""
    rng = np.random.default_rng(3)
    trees = _dense_stand(rng)
    c, r, t0, t1, truth = _two_passes(
        trees, rng.uniform(0.08, 0.2, len(trees)), [0.0, 0.0], [0.9, -0.65], rng, noise=0.01
    )
    sigma = np.full(len(c), 0.5)
    sigma[: len(trees)] = 0.02  # pass A on open road: good GNSS, pass B under canopy
    cfg = AssociationConfig()
    shifts = consensus_shifts(c, r, 0.5 * (t0 + t1), sigma, cfg)
    # Pass A stays; pass B is shifted back by its drift.
    assert np.abs(shifts[: len(trees)]).max() < 0.05
    np.testing.assert_allclose(np.median(shifts[len(trees) :], axis=0), [-0.9, 0.65], atol=0.05)
    a = associate(c + shifts, r, t0, t1, 0.8, cfg)
    _landmarks_are_pure(a.landmark, truth)
    assert a.counts()["used"] >= 0.8 * len(c)
