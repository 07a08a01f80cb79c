"""How long the GNSS-IMU error stays correlated, read from the double stems themselves.

Two passes over one tree see it where the trajectory put it at their two times, so the offset between
their circles is the change of the trajectory's error between those times. The graph models that error
as e(t) = σ(t)·u(t), with σ the reported 1-σ and u a unit second-order Gauss–Markov process of
correlation time τ, so per horizontal axis

    Var(c_i − c_j) = k²·(σ_i² + σ_j² − 2·σ_i·σ_j·ρ(|t_i − t_j| / τ)) + n²,   ρ(x) = (1 + x)·e^(−x),

with k how the true error compares with its reported 1-σ and n the noise of a pass's own circle. Passes
close in time differ little, passes far apart by the full spread: the offsets over the time lags fix τ.
τ sets both how far good open-sky GNSS carries into the stand and how stiff the motion chain is, and it
depends on the receiver, its filter and the canopy: measured here rather than assumed (a wrong τ moved
the stand's common shift from 1.6 to 2.9 cm on a simulated survey whose τ was twice the assumed one).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

FIT_NOISE_M = 0.005  # per-axis noise of one pass's circle centre: a floor under the modelled variance
TRIM_AT = 6.0  # a pair whose offset² exceeds this many times its modelled mean is a wrong association
MAX_STACKS_PER_TREE = 12  # pairs of one tree grow quadratically; a few passes suffice


@dataclass(frozen=True)
class DriftTime:
    """The GNSS-IMU error's correlation time the graph uses, and where it came from (report.json).

    seconds: the τ used; estimated_s: the τ the pass pairs suggest (NaN when too few); sigma_scale: k,
    the pass offsets over the reported 1-σ (1 = as reported; NaN when not estimated); pairs: pass pairs
    it was estimated from; source: where ``seconds`` came from.
    """

    seconds: float
    estimated_s: float
    sigma_scale: float
    pairs: int
    source: str


def gauss_markov_correlation(lag_s: F64, tau_s: float) -> F64:
    """Autocorrelation of a critically damped second-order Gauss–Markov process at ``lag_s``."""
    x = np.abs(lag_s) / tau_s
    return (1.0 + x) * np.exp(-x)


@dataclass(frozen=True)
class PassPairs:
    """Every pair of passes over one tree: time lag, squared horizontal offset, both reported 1-σ."""

    lag_s: F64
    offset2_m2: F64
    sigma_a_m: F64
    sigma_b_m: F64

    def __len__(self) -> int:
        return len(self.lag_s)


def pass_pairs(tree: I64, centre_xy_m: F64, time_s: F64, sigma_m: F64) -> PassPairs:
    """Pairs of passes (stacks) of one tree (``tree`` ≥ 0), as the input trajectory places them."""
    lag, off2, sa, sb = [], [], [], []
    for t in np.unique(tree[tree >= 0]):
        members = np.flatnonzero(tree == t)
        if len(members) > MAX_STACKS_PER_TREE:
            members = members[np.linspace(0, len(members) - 1, MAX_STACKS_PER_TREE).astype(int)]
        i, j = np.triu_indices(len(members), k=1)
        a, b = members[i], members[j]
        lag.append(np.abs(time_s[a] - time_s[b]))
        off2.append(np.sum((centre_xy_m[a] - centre_xy_m[b]) ** 2, axis=1))
        sa.append(sigma_m[a])
        sb.append(sigma_m[b])
    if not lag:
        empty = np.empty(0)
        return PassPairs(empty, empty, empty, empty)
    return PassPairs(*(np.concatenate(x) for x in (lag, off2, sa, sb)))


def _variance_shape(pairs: PassPairs, tau_s: float) -> F64:
    """σ_a² + σ_b² − 2·σ_a·σ_b·ρ: the per-axis variance of a pair's offset for k = 1, without noise."""
    rho = gauss_markov_correlation(pairs.lag_s, tau_s)
    return pairs.sigma_a_m**2 + pairs.sigma_b_m**2 - 2.0 * pairs.sigma_a_m * pairs.sigma_b_m * rho


def _best_fit(pairs: PassPairs, taus: F64, scales2: F64, keep_fraction: float = 1.0) -> tuple[float, float]:
    """(τ, k²) over the grid by maximum likelihood: a 2-D Gaussian offset of per-axis variance v has
    |offset|² exponential with mean 2v, so NLL = log(2v) + |offset|² / (2v) per pair. With
    ``keep_fraction`` < 1 only the best-fitting pairs count (a start that wrong associations cannot pull)."""
    best = (float("nan"), float("nan"), np.inf)
    n_keep = max(1, int(keep_fraction * len(pairs)))
    for tau in taus:
        shape = _variance_shape(pairs, float(tau))
        v = scales2[:, None] * shape[None, :] + FIT_NOISE_M**2
        per_pair = np.log(2.0 * v) + pairs.offset2_m2[None, :] / (2.0 * v)
        if n_keep < len(pairs):
            per_pair = np.partition(per_pair, n_keep - 1, axis=1)[:, :n_keep]
        nll = per_pair.mean(axis=1)
        k = int(np.argmin(nll))
        if nll[k] < best[2]:
            best = (float(tau), float(scales2[k]), float(nll[k]))
    return best[0], best[1]


def _subset(pairs: PassPairs, keep: NDArray[np.bool_]) -> PassPairs:
    return PassPairs(pairs.lag_s[keep], pairs.offset2_m2[keep], pairs.sigma_a_m[keep], pairs.sigma_b_m[keep])


def estimate_drift_time(
    pairs: PassPairs, fallback_s: float, bounds_s: tuple[float, float], min_pairs: int
) -> DriftTime:
    """τ (and k) by maximum likelihood over a log grid within ``bounds_s``, started from a trimmed fit
    and refitted without the pairs it calls wrong associations. Too few pairs, or an estimate at a
    bound (the lags do not span τ), keep ``fallback_s``."""
    if len(pairs) < min_pairs:
        nan = float("nan")
        return DriftTime(fallback_s, nan, nan, 0, f"fallback: {len(pairs)} pass pairs, fewer than {min_pairs}")
    taus = np.geomspace(bounds_s[0], bounds_s[1], 49)
    scales2 = np.geomspace(0.02, 50.0, 61)
    tau, k2 = _best_fit(pairs, taus, scales2, keep_fraction=0.9)
    everything = pairs
    for _ in range(2):  # trim the pairs the fit calls wrong associations, refit on the rest
        v = k2 * _variance_shape(everything, tau) + FIT_NOISE_M**2
        keep = everything.offset2_m2 <= TRIM_AT * 2.0 * v
        if keep.sum() < min_pairs:
            break
        pairs = _subset(everything, keep)
        tau, k2 = _best_fit(pairs, taus, scales2)
    if tau <= taus[0] or tau >= taus[-1]:
        return DriftTime(
            fallback_s,
            tau,
            float(np.sqrt(k2)),
            len(pairs),
            f"fallback: the estimate from {len(pairs)} pass pairs lies at the search bound {tau:.0f} s",
        )
    return DriftTime(tau, tau, float(np.sqrt(k2)), len(pairs), f"estimated from {len(pairs)} pass pairs of the stems")
