"""Association: right partners in sparse stands, never two neighbours merged in dense ones."""

import numpy as np
import pytest

from forestslam.association import AMBIGUOUS, UNMATCHED, associate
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
    assert a.counts() == {"used": 20, "unmatched": 0, "ambiguous": 0, "landmarks": 10}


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
