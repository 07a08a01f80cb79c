"""The GNSS-IMU error's correlation time, estimated from the offsets between passes of the same stems."""

import numpy as np
import pytest

from forestslam.backend.drift_time import (
    PassPairs,
    estimate_drift_time,
    gauss_markov_correlation,
    pass_pairs,
)

BOUNDS = (3.0, 300.0)


def _pairs_from_model(tau_s: float, scale: float, n: int, seed: int) -> PassPairs:
    """Pass pairs drawn from the very model the estimator assumes: per-axis Gaussian offsets."""
    rng = np.random.default_rng(seed)
    lag = np.exp(rng.uniform(0.0, np.log(400.0), n))  # passes seconds to minutes apart
    sa, sb = rng.uniform(0.1, 0.5, n), rng.uniform(0.1, 0.5, n)
    var = scale**2 * (sa**2 + sb**2 - 2 * sa * sb * gauss_markov_correlation(lag, tau_s))
    off = rng.standard_normal((n, 2)) * np.sqrt(var)[:, None]
    return PassPairs(lag, np.sum(off**2, axis=1), sa, sb)


def test_correlation_is_one_at_zero_lag_and_decays():
    rho = gauss_markov_correlation(np.array([0.0, 10.0, 100.0]), 10.0)
    assert rho[0] == 1.0
    assert rho[1] == pytest.approx(2 * np.exp(-1))
    assert rho[2] < 1e-3


@pytest.mark.parametrize("tau_s", [8.0, 30.0, 90.0])
def test_recovers_the_correlation_time_and_the_sigma_scale(tau_s):
    est = estimate_drift_time(_pairs_from_model(tau_s, 1.5, 2000, seed=int(tau_s)), 15.0, BOUNDS, 30)
    assert est.seconds == pytest.approx(tau_s, rel=0.2)
    assert est.sigma_scale == pytest.approx(1.5, rel=0.1)
    assert est.pairs >= 1980  # the exponential tail beyond the trim: a few pairs
    assert est.source.startswith("estimated")


def test_wrong_associations_are_trimmed():
    pairs = _pairs_from_model(30.0, 1.0, 1000, seed=3)
    bad = pairs.offset2_m2.copy()
    bad[:30] = 4.0  # 2 m apart: another tree
    est = estimate_drift_time(PassPairs(pairs.lag_s, bad, pairs.sigma_a_m, pairs.sigma_b_m), 15.0, BOUNDS, 30)
    assert est.seconds == pytest.approx(30.0, rel=0.25)
    assert 960 <= est.pairs <= 970  # the 30 wrong ones, and a few of the exponential tail


def test_too_few_pairs_or_an_estimate_at_the_bound_keeps_the_fallback():
    few = estimate_drift_time(_pairs_from_model(30.0, 1.0, 20, seed=1), 15.0, BOUNDS, 30)
    assert (few.seconds, few.pairs) == (15.0, 0)
    assert "fewer than 30" in few.source
    # Lags far beyond τ: the offsets carry no trace of it, and the search runs into its lower bound.
    est = estimate_drift_time(_pairs_from_model(0.2, 1.0, 2000, seed=2), 15.0, BOUNDS, 30)
    assert est.seconds == 15.0
    assert "bound" in est.source


def test_pass_pairs_are_every_pair_of_one_tree():
    tree = np.array([0, 0, 0, 1, 1, -1])
    xy = np.array([[0.0, 0], [0.3, 0], [0, 0.4], [5, 5], [5, 5.1], [9, 9]])
    t = np.array([0.0, 10, 30, 5, 50, 7])
    p = pass_pairs(tree, xy, t, np.full(6, 0.2))
    assert len(p) == 4  # three pairs of tree 0, one of tree 1, none of the unassociated pass
    assert sorted(p.lag_s) == [10.0, 20.0, 30.0, 45.0]
    assert sorted(np.round(p.offset2_m2, 6)) == [0.01, 0.09, 0.16, 0.25]
