"""The GNSS-IMU error model of the pose graph: how far consecutive poses may bend (motion edges with
random-walk densities derived from the trajectory's own 1-σ columns), and where the trajectory really
is: its error as a smooth second-order Gauss–Markov process scaled by the reported 1-σ (knot states,
linear, Huber-robust transitions against jumps), or independent absolute anchors at a low rate.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..config import GraphConfig
from ..geometry.pose import Trajectory
from .robust import huber_sqrt_weights

logger = logging.getLogger(__name__)

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

SMOOTH_TIE_SIGMA = 1e-3  # how exactly a knot's state u equals its pose's error / σ (u is unit-variance)


@dataclass(frozen=True)
class MotionModel:
    """Random-walk densities of the drift, and where they came from (reported in report.json)."""

    position_m_per_sqrt_s: float
    vertical_m_per_sqrt_s: float
    heading_deg_per_sqrt_s: float
    roll_pitch_deg_per_sqrt_s: float
    source: str


def motion_model(trajectory: Trajectory, cfg: GraphConfig) -> MotionModel:
    """Random-walk densities: configured, or derived from the trajectory's own 1-σ columns.

    A drift of amplitude σ that decorrelates over τ seconds is matched by a random walk of density
    σ / √τ; σ is taken as a high percentile of the reported 1-σ, which is what the canopy costs.
    """
    if cfg.position_random_walk_m_per_sqrt_s > 0:
        return MotionModel(
            cfg.position_random_walk_m_per_sqrt_s,
            cfg.vertical_random_walk_m_per_sqrt_s,
            cfg.heading_random_walk_deg_per_sqrt_s,
            cfg.roll_pitch_random_walk_deg_per_sqrt_s,
            "configured",
        )
    if trajectory.sigma_xyz_m is not None and trajectory.sigma_rpy_deg is not None:
        sig_xy = float(np.percentile(np.hypot(*trajectory.sigma_xyz_m[:, :2].T) / np.sqrt(2), 90))
        sig_z = float(np.percentile(trajectory.sigma_xyz_m[:, 2], 90))
        sig_yaw = float(np.percentile(trajectory.sigma_rpy_deg[:, 2], 90))
        sig_rp = float(np.percentile(trajectory.sigma_rpy_deg[:, :2], 90))
        source = "trajectory 1-sigma columns (90th percentile) over the correlation time"
    else:
        sig_xy, sig_z, sig_yaw, sig_rp = (
            cfg.default_sigma_xy_m,
            cfg.default_sigma_z_m,
            cfg.default_sigma_yaw_deg,
            cfg.default_sigma_roll_pitch_deg,
        )
        source = "graph.default_sigma_* (the trajectory has no 1-sigma columns) over the correlation time"
    root_tau = np.sqrt(cfg.correlation_time_s) * cfg.motion_stiffness  # stiffer: a smaller density
    return MotionModel(
        max(sig_xy, 0.01) / root_tau,
        max(sig_z, 0.005) / root_tau,
        max(sig_yaw, 0.005) / root_tau,
        max(sig_rp, 0.001) / root_tau,
        source,
    )


def edge_densities(trajectory: Trajectory, motion: MotionModel, cfg: GraphConfig) -> F64:
    """(n − 1, 6) random-walk density of every motion edge [rot x, y, z (rad), trans x, y, z (m)] per √s.

    With ``graph.motion_from_local_sigma`` and 1-σ columns, each edge takes the density the error
    process allows where it is: the larger reported 1-σ of its two samples over √τ (and the same floors
    as :func:`motion_model`), so open-sky stretches, whose error barely moves, stay as stiff as their
    GNSS says, and the canopy as loose as it costs. Otherwise every edge takes :func:`motion_model`'s.
    """
    n = len(trajectory)
    global_dens = np.array(
        [np.radians(motion.roll_pitch_deg_per_sqrt_s)] * 2
        + [np.radians(motion.heading_deg_per_sqrt_s)]
        + [motion.position_m_per_sqrt_s] * 2
        + [motion.vertical_m_per_sqrt_s]
    )
    sigma_xyz, sigma_rpy = trajectory.sigma_xyz_m, trajectory.sigma_rpy_deg
    if not (
        cfg.motion_from_local_sigma
        and motion.source != "configured"
        and sigma_xyz is not None
        and sigma_rpy is not None
    ):
        return np.tile(global_dens, (max(n - 1, 0), 1))
    sx = np.maximum(np.hypot(*sigma_xyz[:, :2].T) / np.sqrt(2), 0.01)
    sz = np.maximum(sigma_xyz[:, 2], 0.005)
    syaw = np.radians(np.maximum(sigma_rpy[:, 2], 0.005))
    srp = np.radians(np.maximum(sigma_rpy[:, :2].max(axis=1), 0.001))
    root_tau = cfg.motion_stiffness * np.sqrt(cfg.correlation_time_s)
    per_sample = np.column_stack([srp, srp, syaw, sx, sx, sz]) / root_tau
    return np.maximum(per_sample[:-1], per_sample[1:])


def smooth_error_transition(h_s: float, tau_s: float) -> tuple[F64, F64]:
    """Transition Φ (2×2) and process covariance Q (2×2) of a unit-variance second-order Gauss–Markov
    process (critically damped, correlation time τ) over ``h_s`` seconds; state [u, du/dt].

    A GNSS-IMU error is the output of a filter that integrates inertial data: smooth (once
    differentiable), correlated over tens of seconds. Van Loan's method gives the exact discretisation.
    """
    from scipy.linalg import expm, solve_continuous_lyapunov

    A = np.array([[0.0, 1.0], [-1.0 / tau_s**2, -2.0 / tau_s]])
    BBt = np.array([[0.0, 0.0], [0.0, 1.0]])
    scale = 1.0 / solve_continuous_lyapunov(A, -BBt)[0, 0]  # noise density giving Var(u) = 1
    M = np.zeros((4, 4))
    M[:2, :2] = -A
    M[:2, 2:] = scale * BBt
    M[2:, 2:] = A.T
    G = expm(M * h_s)
    phi = G[2:, 2:].T
    return phi, phi @ G[:2, 2:]


def stationary_covariance(tau_s: float) -> F64:
    from scipy.linalg import solve_continuous_lyapunov

    A = np.array([[0.0, 1.0], [-1.0 / tau_s**2, -2.0 / tau_s]])
    P = solve_continuous_lyapunov(A, -np.array([[0.0, 0.0], [0.0, 1.0]]))
    return P / P[0, 0]


def knot_sigmas(trajectory: Trajectory, knots: I64, cfg: GraphConfig, scale: float = 1.0) -> F64:
    """(k, 6) reported 1-σ × ``scale`` at the given poses, tangent order [roll, pitch, yaw (rad), x, y, z (m)];
    the trajectory's own columns, else the configured defaults."""
    if trajectory.sigma_xyz_m is not None:
        sxyz = trajectory.sigma_xyz_m[knots]
    else:
        sxyz = np.tile([cfg.default_sigma_xy_m, cfg.default_sigma_xy_m, cfg.default_sigma_z_m], (len(knots), 1))
    if trajectory.sigma_rpy_deg is not None:
        srpy = trajectory.sigma_rpy_deg[knots]
    else:
        srpy = np.tile([cfg.default_sigma_roll_pitch_deg] * 2 + [cfg.default_sigma_yaw_deg], (len(knots), 1))
    sxyz = np.maximum(sxyz * scale, cfg.error_sigma_floor_m)
    srpy = np.radians(np.maximum(srpy * scale, cfg.error_sigma_floor_deg))
    return np.column_stack([srpy, sxyz])


def error_knots(n_poses: int, time_s: F64, extra_nodes: I64, interval_s: float) -> I64:
    """Poses carrying the smooth error prior: every ``interval_s`` and every observed pose."""
    dt = float(np.median(np.diff(time_s))) if n_poses > 1 else 1.0
    step = max(1, int(round(interval_s / dt)))
    return np.union1d(np.union1d(np.arange(0, n_poses, step), extra_nodes), [n_poses - 1]).astype(np.int64)


def add_smooth_error_prior(
    gtsam, graph, values, trajectory: Trajectory, input_poses, start_poses, knots: I64, cfg: GraphConfig
) -> "ErrorTransitions":
    """The GNSS-IMU error as a smooth process: e(t) = σ(t)·u(t), u a unit second-order Gauss–Markov process.

    σ(t) is the trajectory's own 1-σ (centimetres on open road, decimetres under canopy), so the road
    holds the block in place and the canopy stretches bend smoothly between the stems, instead of
    many correlated 1 Hz fixes each claiming to be independent.

    Each knot carries a state S = [u, du/dt] (12-vector), tied to its pose by u = e/σ, where the error
    e = −blockdiag(R, R)·ξ is linear in the pose's tangent ξ at the input (corrections are decimetres
    and tenths of a degree, so the linearisation is exact to well below a millimetre). The whole prior
    is therefore linear: it enters as LinearContainerFactors, evaluated in C++ with no Python callback.
    """
    from gtsam.symbol_shorthand import S, X

    sig = knot_sigmas(trajectory, knots, cfg)
    t = trajectory.time_s[knots]
    rot = trajectory.rotations[knots].as_matrix()
    lin_point = gtsam.Values()
    unit = gtsam.noiseModel.Unit.Create(12)
    tie = gtsam.noiseModel.Isotropic.Sigma(6, SMOOTH_TIE_SIGMA)
    u0 = np.empty((len(knots), 6))
    for j, k in enumerate(knots):
        lin_point.insert(X(int(k)), input_poses[k])
        lin_point.insert(S(j), np.zeros(12))
        xi = gtsam.Pose3.Logmap(input_poses[k].between(start_poses[k]))
        D = np.kron(np.eye(2), rot[j]) / sig[j][:, None]
        u0[j] = -D @ xi
        # u_j = −(D/σ)·ξ_j  →  (D/σ)·ξ_j + [I 0]·S_j = 0
        graph.add(
            gtsam.LinearContainerFactor(
                gtsam.JacobianFactor(X(int(k)), D, S(j), np.hstack([np.eye(6), np.zeros((6, 6))]), np.zeros(6), tie),
                lin_point,
            )
        )
    rate0 = np.gradient(u0, t, axis=0) if len(knots) > 1 else np.zeros_like(u0)
    for j in range(len(knots)):
        values.insert(S(j), np.concatenate([u0[j], rate0[j]]))
    # The first state starts from the stationary spread; then one transition per pair of knots.
    L0 = np.linalg.cholesky(np.linalg.inv(np.kron(stationary_covariance(cfg.correlation_time_s), np.eye(6)))).T
    graph.add(gtsam.LinearContainerFactor(gtsam.JacobianFactor(S(0), L0, np.zeros(12), unit), lin_point))
    A_a = np.empty((len(knots) - 1, 12, 12))
    A_b = np.empty_like(A_a)
    cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
    for j in range(len(knots) - 1):
        h = round(float(t[j + 1] - t[j]), 6)
        if h not in cache:
            phi, Q = smooth_error_transition(h, cfg.correlation_time_s)
            L = np.linalg.cholesky(np.linalg.inv(np.kron(Q, np.eye(6)) + 1e-12 * np.eye(12))).T
            cache[h] = (-L @ np.kron(phi, np.eye(6)), L)
        A_a[j], A_b[j] = cache[h]
    return ErrorTransitions(A_a, A_b)


@dataclass(frozen=True)
class ErrorTransitions:
    """Whitened transitions of the smooth error prior between consecutive knot states S_j, S_j+1:
    residual A_a[j]·S_j + A_b[j]·S_j+1. Kept out of the fixed graph because they are robust: a GNSS
    jump (decimetres within a second) is an outlier of the smooth process, reweighted (Huber) each
    relinearisation like the stems."""

    A_a: F64
    A_b: F64

    def factors(self, gtsam, states: F64, huber_k: float) -> tuple[list, int]:
        """LinearContainerFactors weighted at the current states (k, 12); and how many were down-weighted."""
        from gtsam.symbol_shorthand import S

        r = np.einsum("jab,jb->ja", self.A_a, states[:-1]) + np.einsum("jab,jb->ja", self.A_b, states[1:])
        norm = np.sqrt(np.einsum("ja,ja->j", r, r))
        w = huber_sqrt_weights(norm, huber_k * np.sqrt(12.0))
        unit = gtsam.noiseModel.Unit.Create(12)
        lin_point = gtsam.Values()
        for j in range(len(states)):
            lin_point.insert(S(j), np.zeros(12))
        out = [
            gtsam.LinearContainerFactor(
                gtsam.JacobianFactor(S(j), w[j] * self.A_a[j], S(j + 1), w[j] * self.A_b[j], np.zeros(12), unit),
                lin_point,
            )
            for j in range(len(w))
        ]
        return out, int(np.count_nonzero(w < 1.0))


def add_independent_anchors(gtsam, graph, trajectory: Trajectory, input_poses, dt_s: float, cfg: GraphConfig) -> None:
    """Absolute anchors at gnss_rate_hz, each its reported 1-σ × gnss_sigma_scale (errors are correlated,
    so 1 Hz fixes are far from independent), robust (Huber) against GNSS jumps."""
    from gtsam.symbol_shorthand import X

    n = len(trajectory)
    step = max(1, int(round(1.0 / (cfg.gnss_rate_hz * dt_s))))
    anchors = np.union1d(np.arange(0, n, step), [n - 1]).astype(np.int64)
    sig = knot_sigmas(trajectory, anchors, cfg, scale=cfg.gnss_sigma_scale)
    sig[:, 3:] = np.maximum(sig[:, 3:], cfg.gnss_sigma_floor_m)
    huber = gtsam.noiseModel.mEstimator.Huber.Create(cfg.gnss_huber_k)
    for a, sg in zip(anchors, sig):
        noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Diagonal.Sigmas(sg))
        graph.add(gtsam.PriorFactorPose3(X(int(a)), input_poses[a], noise))
