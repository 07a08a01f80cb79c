"""Robust kernels as iteratively reweighted least squares weights: Huber per residual, Cauchy per
observation (so one wrong association cannot bend the trajectory)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


def huber_sqrt_weights(e: F64, k: float) -> F64:
    a = np.abs(e)
    return np.sqrt(np.where(a <= k, 1.0, k / np.maximum(a, 1e-12)))


def cauchy_weights(whitened_norm: F64, k: F64) -> F64:
    return 1.0 / (1.0 + (whitened_norm / k) ** 2)
