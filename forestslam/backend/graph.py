"""The pose graph (GTSAM): a 200 Hz chain of poses, a smooth GNSS-IMU error, stems that must look circular.

Built as numbered steps, as the GTSAM examples do:

1. one ``Pose3`` node per trajectory sample, initialised with the input trajectory;
2. motion factors between consecutive poses: the input's relative motion, with a random-walk noise
   whose density comes from the data (the trajectory's own 1-σ columns over the drift time scale);
3. where the trajectory really is: the GNSS-IMU error as a smooth second-order Gauss–Markov process
   scaled by the reported 1-σ (knot states, linear, Huber-robust transitions against jumps), or
   independent absolute anchors at a low rate, weak and robust;
4. one landmark per associated stem: circle centre and radius at a reference height, lean and taper
   (cx, cy, r, lean_x, lean_y, taper), so that every band of the stem column agrees;
5. circularity terms: every point of an observation, held in the body frame of its pose, must lie on
   the landmark's circle seen from above; per-point Huber weights, a Cauchy kernel per observation so
   one wrong association cannot bend the trajectory. They are linearised in numpy at the current
   estimate and re-solved until nothing moves (:func:`optimize`): no Python runs inside GTSAM;
6. where stems were surveyed (control stems), their landmarks held at the surveyed positions
   (:class:`ControlPriors`, Huber-robust, reweighted in the same loop).

GTSAM's CamelCase stays in this module.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ..config import GraphConfig
from ..errors import OptimizationError
from ..geometry.pose import Trajectory

logger = logging.getLogger(__name__)

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
LANDMARK_DIM = 6  # cx, cy, r, lean_x, lean_y, taper
BLOCK_DIM = 6 + LANDMARK_DIM  # one observation: its pose tangent and its landmark
COARSE_CONVERGENCE_FACTOR = 20.0  # coarse round: converged at 20 × graph.convergence_m (1 cm by default)
SMOOTH_TIE_SIGMA = 1e-3  # how exactly a knot's state u equals its pose's error / σ (u is unit-variance)


@dataclass(frozen=True)
class StemConstraints:
    """Associated observations, ready for the graph (CSR layout over their points).

    node : (m,) trajectory sample each observation is attached to.
    landmark : (m,) landmark index of each observation.
    offsets : (m + 1,) start of each observation's points in ``points_body_m``.
    points_body_m : (N, 3) points in the body frame of the node's *input* pose.
    landmark_init : (k, 6) cx, cy, r, lean_x, lean_y, taper in the local world frame; r and the lean
        are also the priors' means (the observations' own fits agree on them), taper's is zero.
    landmark_z_ref_m : (k,) height at which (cx, cy) is the centre and r the radius (lean and taper
        are per metre from there).
    centre_body_m : (m, 3) each observation's own circle-fit centre (at its points' mean height), in
        the body frame of its node; used by the coarse first round.
    control : absolute ties of some landmarks to surveyed stems (None: the GNSS alone holds the stand).
    """

    node: I64
    landmark: I64
    offsets: I64
    points_body_m: F64
    landmark_init: F64
    landmark_z_ref_m: F64
    centre_body_m: F64
    control: "ControlPriors | None" = None

    @property
    def n_observations(self) -> int:
        return int(self.node.shape[0])

    @property
    def n_landmarks(self) -> int:
        return int(self.landmark_init.shape[0])


@dataclass(frozen=True)
class ControlPriors:
    """Absolute ties: landmark ``landmark[i]``'s centre (cx, cy at its reference height) must lie at
    ``xy_m[i]`` (local metres) with 1-σ ``sigma_m[i]``, Huber-robust at ``huber_k`` σ.

    The target is the surveyed position at 1.3 m carried up the tree's own lean, as the corrected cloud
    shows it (see :func:`forestslam.pipeline.control_tie`): the landmark's lean, fitted on a half-metre slice, is
    too loose to carry a 1.3 m position two metres up.
    """

    landmark: I64
    xy_m: F64
    sigma_m: F64
    huber_k: float

    def residuals_m(self, landmarks: F64) -> F64:
        """(c, 2) landmark centre minus its target."""
        return landmarks[self.landmark, :2] - self.xy_m

    def factors(self, gtsam, landmarks: F64) -> list:
        """LinearContainerFactors weighted (Huber) at the current landmarks (k, 5)."""
        from gtsam.symbol_shorthand import L

        norm = np.hypot(*self.residuals_m(landmarks).T) / self.sigma_m
        w = _huber_sqrt_weights(norm, self.huber_k)
        unit = gtsam.noiseModel.Unit.Create(2)
        select = np.zeros((2, LANDMARK_DIM))
        select[0, 0] = select[1, 1] = 1.0
        out = []
        for j, target, s, wi in zip(self.landmark, self.xy_m, self.sigma_m, w):
            lin_point = gtsam.Values()
            lin_point.insert(L(int(j)), np.zeros(LANDMARK_DIM))  # linear in the landmark: exact anywhere
            out.append(gtsam.LinearContainerFactor(
                gtsam.JacobianFactor(L(int(j)), (wi / s) * select, (wi / s) * target, unit), lin_point))
        return out


@dataclass(frozen=True)
class MotionModel:
    """Random-walk densities of the drift, and where they came from (reported in report.json)."""

    position_m_per_sqrt_s: float
    vertical_m_per_sqrt_s: float
    heading_deg_per_sqrt_s: float
    roll_pitch_deg_per_sqrt_s: float
    source: str


@dataclass(frozen=True)
class GraphResult:
    """The optimised trajectory and landmarks, with the optimizer's statistics."""

    trajectory: Trajectory
    landmarks: F64              # (k, 6)
    motion: MotionModel
    stats: dict = field(default_factory=dict)


def motion_model(trajectory: Trajectory, cfg: GraphConfig) -> MotionModel:
    """Random-walk densities: configured, or derived from the trajectory's own 1-σ columns.

    A drift of amplitude σ that decorrelates over τ seconds is matched by a random walk of density
    σ / √τ; σ is taken as a high percentile of the reported 1-σ, which is what the canopy costs.
    """
    if cfg.position_random_walk_m_per_sqrt_s > 0:
        return MotionModel(cfg.position_random_walk_m_per_sqrt_s, cfg.vertical_random_walk_m_per_sqrt_s,
                           cfg.heading_random_walk_deg_per_sqrt_s, cfg.roll_pitch_random_walk_deg_per_sqrt_s,
                           "configured")
    if trajectory.sigma_xyz_m is not None and trajectory.sigma_rpy_deg is not None:
        sig_xy = float(np.percentile(np.hypot(*trajectory.sigma_xyz_m[:, :2].T) / np.sqrt(2), 90))
        sig_z = float(np.percentile(trajectory.sigma_xyz_m[:, 2], 90))
        sig_yaw = float(np.percentile(trajectory.sigma_rpy_deg[:, 2], 90))
        sig_rp = float(np.percentile(trajectory.sigma_rpy_deg[:, :2], 90))
        source = "trajectory 1-sigma columns (90th percentile) over drift_time_s"
    else:
        sig_xy, sig_z, sig_yaw, sig_rp = (cfg.default_sigma_xy_m, cfg.default_sigma_z_m,
                                          cfg.default_sigma_yaw_deg, cfg.default_sigma_roll_pitch_deg)
        source = "graph.default_sigma_* (the trajectory has no 1-sigma columns) over drift_time_s"
    root_tau = np.sqrt(cfg.drift_time_s) * cfg.motion_stiffness  # stiffer: a smaller density
    return MotionModel(max(sig_xy, 0.01) / root_tau, max(sig_z, 0.005) / root_tau,
                       max(sig_yaw, 0.005) / root_tau, max(sig_rp, 0.001) / root_tau, source)


def edge_densities(trajectory: Trajectory, motion: MotionModel, cfg: GraphConfig) -> F64:
    """(n − 1, 6) random-walk density of every motion edge [rot x, y, z (rad), trans x, y, z (m)] per √s.

    With ``graph.motion_from_local_sigma`` and 1-σ columns, each edge takes the density the error
    process allows where it is: the larger reported 1-σ of its two samples over √τ (and the same floors
    as :func:`motion_model`), so open-sky stretches, whose error barely moves, stay as stiff as their
    GNSS says, and the canopy as loose as it costs. Otherwise every edge takes :func:`motion_model`'s.
    """
    n = len(trajectory)
    global_dens = np.array([np.radians(motion.roll_pitch_deg_per_sqrt_s)] * 2 + [np.radians(motion.heading_deg_per_sqrt_s)]
                           + [motion.position_m_per_sqrt_s] * 2 + [motion.vertical_m_per_sqrt_s])
    local = (cfg.motion_from_local_sigma and motion.source != "configured"
             and trajectory.sigma_xyz_m is not None and trajectory.sigma_rpy_deg is not None)
    if not local:
        return np.tile(global_dens, (max(n - 1, 0), 1))
    sx = np.maximum(np.hypot(*trajectory.sigma_xyz_m[:, :2].T) / np.sqrt(2), 0.01)
    sz = np.maximum(trajectory.sigma_xyz_m[:, 2], 0.005)
    syaw = np.radians(np.maximum(trajectory.sigma_rpy_deg[:, 2], 0.005))
    srp = np.radians(np.maximum(trajectory.sigma_rpy_deg[:, :2].max(axis=1), 0.001))
    per_sample = np.column_stack([srp, srp, syaw, sx, sx, sz]) / (cfg.motion_stiffness * np.sqrt(cfg.drift_time_s))
    return np.maximum(per_sample[:-1], per_sample[1:])


def _circle_residuals(pose_R: F64, pose_t: F64, lm: F64, dz_m, p_body: F64, want_jacobians: bool):
    """Per-point distance from the landmark circle, and its Jacobians (pose tangent [ω, v], landmark).

    One pose and landmark for all points, or one per point: ``pose_R`` (3, 3) or (n, 3, 3), ``pose_t``
    (3,) or (n, 3), ``lm`` (5,) or (n, 5). ``dz_m`` (scalar or (n,)) is each point's height above the
    landmark's reference height, fixed from the input: stems do not observe height, and letting the
    pose's z move the lean term would trade height for lean freely.
    """
    R = np.broadcast_to(pose_R, (len(p_body), 3, 3))
    lm = np.broadcast_to(lm, (len(p_body), LANDMARK_DIM))
    dz = np.broadcast_to(dz_m, (len(p_body),))
    q = np.einsum("nij,nj->ni", R, p_body) + pose_t
    lean = lm[:, 3:5]
    d = q[:, :2] - lm[:, :2] - dz[:, None] * lean
    dist = np.sqrt(np.einsum("ij,ij->i", d, d))
    e = dist - lm[:, 2] - dz * lm[:, 5]
    if not want_jacobians:
        return e, None, None
    u = d / np.maximum(dist, 1e-12)[:, None]
    # de/dq = [u_x, u_y, 0]; dq/dω = -R [p]x, dq/dv = R (GTSAM's right perturbation T·Exp(ξ)).
    gR = np.einsum("ni,nij->nj", u, R[:, :2, :])     # (n, 3) = de/dv
    J_pose = np.empty((len(e), 6))
    J_pose[:, 3:] = gR
    J_pose[:, :3] = np.cross(p_body, gR)             # de/dω = -gR·[p]x = p × gR
    J_lm = np.empty((len(e), LANDMARK_DIM))
    J_lm[:, :2] = -u
    J_lm[:, 2] = -1.0
    J_lm[:, 3:5] = -u * dz[:, None]
    J_lm[:, 5] = -dz
    return e, J_pose, J_lm


def _centre_residuals(pose_R: F64, pose_t: F64, lm: F64, dz_m: F64, c_body: F64):
    """Horizontal offsets (m, 2) of observations' fitted centres from their landmark axes, and Jacobians
    (m, 2, 6) and (m, 2, 5); one pose, landmark, centre and fixed height ``dz_m`` per observation."""
    q = np.einsum("mij,mj->mi", pose_R, c_body) + pose_t
    lean = lm[:, 3:5]
    e = q[:, :2] - lm[:, :2] - dz_m[:, None] * lean
    m = len(e)
    gR = pose_R[:, :2, :]                                          # de/dv: the horizontal rows of R
    J_pose = np.concatenate([np.cross(c_body[:, None, :], gR), gR], axis=2)   # rows: c × (g_k R), g_k R
    J_lm = np.zeros((m, 2, LANDMARK_DIM))
    J_lm[:, 0, 0] = J_lm[:, 1, 1] = -1.0
    J_lm[:, 0, 3] = J_lm[:, 1, 4] = -dz_m
    return e, J_pose, J_lm


def _huber_sqrt_weights(e: F64, k: float) -> F64:
    a = np.abs(e)
    return np.sqrt(np.where(a <= k, 1.0, k / np.maximum(a, 1e-12)))


def _cauchy_weights(whitened_norm: F64, k: F64) -> F64:
    return 1.0 / (1.0 + (whitened_norm / k) ** 2)


@dataclass(frozen=True)
class StemTerms:
    """The stem measurements linearised at the current estimate, one information block per observation.

    Each observation's rows (its points, or its centre in the coarse round) are whitened and weighted
    (per-point Huber, per-observation Cauchy), then folded into normal equations over its pose tangent
    and landmark: information (m, 12, 12), vector (m, 12), constant (m,). ``rms_m`` is each
    observation's RMS residual and ``weight`` its Cauchy weight (1 = fully trusted).
    """

    information: F64
    vector: F64
    constant: F64
    rms_m: F64
    weight: F64


def stem_heights(trajectory: Trajectory, constraints: StemConstraints) -> tuple[F64, F64]:
    """Heights of every point and every observation centre above their landmark's reference, as the
    input trajectory places them (fixed: see :func:`_circle_residuals`)."""
    c = constraints
    R = trajectory.rotations[c.node].as_matrix()
    t = trajectory.xyz_m[c.node]
    z_ref = c.landmark_z_ref_m[c.landmark]
    obs = np.repeat(np.arange(c.n_observations), np.diff(c.offsets))
    z_pts = np.einsum("nj,nj->n", R[obs, 2, :], c.points_body_m) + t[obs, 2]
    z_ctr = np.einsum("mj,mj->m", R[:, 2, :], c.centre_body_m) + t[:, 2]
    return z_pts - z_ref[obs], z_ctr - z_ref


def linearize_stem_terms(pose_R: F64, pose_t: F64, landmarks: F64, constraints: StemConstraints,
                         heights: tuple[F64, F64], cfg: GraphConfig, kernel_m: float, coarse: bool) -> StemTerms:
    """Linearise every observation at once (numpy; no per-factor Python in the optimizer).

    ``pose_R`` (m, 3, 3), ``pose_t`` (m, 3): the current poses of the observations' nodes;
    ``landmarks`` (k, 5) the current landmarks. The whitened error of an observation is
    sqrt(n_eff)·rms/σ_pt: the Cauchy kernel acts at rms ≈ ``kernel_m``, and an observation weighs at
    most ``max_points_per_observation`` independent points however many it has (points of one scan
    are correlated).
    """
    c = constraints
    m = c.n_observations
    lm = landmarks[c.landmark]
    dz_points, dz_centres = heights
    if coarse:
        e, Jp, Jl = _centre_residuals(pose_R, pose_t, lm, dz_centres, c.centre_body_m)
        A = np.concatenate([Jp, Jl], axis=2) / cfg.centre_sigma_m           # (m, 2, 12)
        r = e / cfg.centre_sigma_m
        norm = np.sqrt(np.einsum("mk,mk->m", r, r))
        w = _huber_sqrt_weights(norm, kernel_m / cfg.centre_sigma_m) ** 2  # Huber on the centre
        info = np.einsum("mki,mkj->mij", A, A) * w[:, None, None]
        vec = -np.einsum("mki,mk->mi", A, r) * w[:, None]
        const = np.einsum("mk,mk->m", r, r) * w
        return StemTerms(info, vec, const, np.sqrt(np.einsum("mk,mk->m", e, e)), w)
    counts = np.diff(c.offsets)
    obs_of_point = np.repeat(np.arange(m), counts)
    e, Jp, Jl = _circle_residuals(pose_R[obs_of_point], pose_t[obs_of_point], lm[obs_of_point], dz_points,
                                  c.points_body_m, True)
    n_eff = np.minimum(counts, cfg.max_points_per_observation)
    sigma = cfg.point_sigma_m * np.sqrt(counts / np.maximum(n_eff, 1))
    hub = _huber_sqrt_weights(e, cfg.point_huber_m) / sigma[obs_of_point]
    rw = e * hub
    whitened = np.sqrt(np.bincount(obs_of_point, rw * rw, minlength=m))
    weight = _cauchy_weights(whitened, np.sqrt(n_eff) * kernel_m / cfg.point_sigma_m)
    scale = hub * np.sqrt(weight[obs_of_point])
    A = np.concatenate([Jp, Jl], axis=1) * scale[:, None]                    # (N, 12)
    b = -e * scale
    info = np.empty((m, BLOCK_DIM, BLOCK_DIM))
    vec = np.empty((m, BLOCK_DIM))
    for o in range(m):                                                       # one 12×12 block each
        sl = slice(c.offsets[o], c.offsets[o + 1])
        info[o] = A[sl].T @ A[sl]
        vec[o] = A[sl].T @ b[sl]
    const = np.bincount(obs_of_point, b * b, minlength=m)
    rms = np.sqrt(np.bincount(obs_of_point, e * e, minlength=m) / np.maximum(counts, 1))
    return StemTerms(info, vec, const, rms, weight)


def _stem_factors(gtsam, terms: StemTerms, constraints: StemConstraints, values) -> list:
    """One LinearContainerFactor per observation, linearised at ``values``: C++ from here on."""
    from gtsam.symbol_shorthand import L, X

    out = []
    for o in range(constraints.n_observations):
        xk, lk = X(int(constraints.node[o])), L(int(constraints.landmark[o]))
        G, g = terms.information[o], terms.vector[o]
        hf = gtsam.HessianFactor(xk, lk, G[:6, :6], G[:6, 6:], g[:6], G[6:, 6:], g[6:], float(terms.constant[o]))
        point = gtsam.Values()
        point.insert(xk, values.atPose3(xk))
        point.insert(lk, values.atVector(lk))
        out.append(gtsam.LinearContainerFactor(hf, point))
    return out


def smooth_error_transition(h_s: float, tau_s: float) -> tuple[F64, F64]:
    """Transition Φ (2×2) and process covariance Q (2×2) of a unit-variance second-order Gauss–Markov
    process (critically damped, correlation time τ) over ``h_s`` seconds; state [u, du/dt].

    A GNSS-IMU error is the output of a filter that integrates inertial data: smooth (once
    differentiable), correlated over tens of seconds. Van Loan's method gives the exact discretisation.
    """
    from scipy.linalg import expm, solve_continuous_lyapunov

    A = np.array([[0.0, 1.0], [-1.0 / tau_s ** 2, -2.0 / tau_s]])
    BBt = np.array([[0.0, 0.0], [0.0, 1.0]])
    scale = 1.0 / solve_continuous_lyapunov(A, -BBt)[0, 0]   # noise density giving Var(u) = 1
    M = np.zeros((4, 4))
    M[:2, :2] = -A
    M[:2, 2:] = scale * BBt
    M[2:, 2:] = A.T
    G = expm(M * h_s)
    phi = G[2:, 2:].T
    return phi, phi @ G[:2, 2:]


def _stationary_covariance(tau_s: float) -> F64:
    from scipy.linalg import solve_continuous_lyapunov

    A = np.array([[0.0, 1.0], [-1.0 / tau_s ** 2, -2.0 / tau_s]])
    P = solve_continuous_lyapunov(A, -np.array([[0.0, 0.0], [0.0, 1.0]]))
    return P / P[0, 0]


def _knot_sigmas(trajectory: Trajectory, knots: I64, cfg: GraphConfig, scale: float = 1.0) -> F64:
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


def _add_smooth_error_prior(gtsam, graph, values, trajectory: Trajectory, input_poses, start_poses, knots: I64,
                            cfg: GraphConfig) -> "ErrorTransitions":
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

    sig = _knot_sigmas(trajectory, knots, cfg)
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
        graph.add(gtsam.LinearContainerFactor(
            gtsam.JacobianFactor(X(int(k)), D, S(j), np.hstack([np.eye(6), np.zeros((6, 6))]), np.zeros(6), tie),
            lin_point))
    rate0 = np.gradient(u0, t, axis=0) if len(knots) > 1 else np.zeros_like(u0)
    for j in range(len(knots)):
        values.insert(S(j), np.concatenate([u0[j], rate0[j]]))
    # The first state starts from the stationary spread; then one transition per pair of knots.
    L0 = np.linalg.cholesky(np.linalg.inv(np.kron(_stationary_covariance(cfg.drift_time_s), np.eye(6)))).T
    graph.add(gtsam.LinearContainerFactor(gtsam.JacobianFactor(S(0), L0, np.zeros(12), unit), lin_point))
    A_a = np.empty((len(knots) - 1, 12, 12))
    A_b = np.empty_like(A_a)
    cache: dict[float, tuple[F64, F64]] = {}
    for j in range(len(knots) - 1):
        h = round(float(t[j + 1] - t[j]), 6)
        if h not in cache:
            phi, Q = smooth_error_transition(h, cfg.drift_time_s)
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
        w = _huber_sqrt_weights(norm, huber_k * np.sqrt(12.0))
        unit = gtsam.noiseModel.Unit.Create(12)
        lin_point = gtsam.Values()
        for j in range(len(states)):
            lin_point.insert(S(j), np.zeros(12))
        out = [gtsam.LinearContainerFactor(gtsam.JacobianFactor(S(j), w[j] * self.A_a[j], S(j + 1), w[j] * self.A_b[j],
                                                                np.zeros(12), unit), lin_point)
               for j in range(len(w))]
        return out, int(np.count_nonzero(w < 1.0))


def _add_independent_anchors(gtsam, graph, trajectory: Trajectory, input_poses, dt_s: float, cfg: GraphConfig) -> None:
    """Absolute anchors at gnss_rate_hz, each its reported 1-σ × gnss_sigma_scale (errors are correlated,
    so 1 Hz fixes are far from independent), robust (Huber) against GNSS jumps."""
    from gtsam.symbol_shorthand import X

    n = len(trajectory)
    step = max(1, int(round(1.0 / (cfg.gnss_rate_hz * dt_s))))
    anchors = np.union1d(np.arange(0, n, step), [n - 1]).astype(np.int64)
    sig = _knot_sigmas(trajectory, anchors, cfg, scale=cfg.gnss_sigma_scale)
    sig[:, 3:] = np.maximum(sig[:, 3:], cfg.gnss_sigma_floor_m)
    huber = gtsam.noiseModel.mEstimator.Huber.Create(cfg.gnss_huber_k)
    for a, sg in zip(anchors, sig):
        noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Diagonal.Sigmas(sg))
        graph.add(gtsam.PriorFactorPose3(X(int(a)), input_poses[a], noise))


def gtsam_poses(trajectory: Trajectory) -> list:
    """One gtsam.Pose3 per sample: a warm start for :func:`optimize`."""
    import gtsam

    return _poses_from_trajectory(gtsam, trajectory)


def _poses_from_trajectory(gtsam, trajectory: Trajectory):
    R = trajectory.rotations.as_matrix()
    return [gtsam.Pose3(gtsam.Rot3(R[i]), trajectory.xyz_m[i]) for i in range(len(trajectory))]


def build_graph(trajectory: Trajectory, constraints: StemConstraints, cfg: GraphConfig,
                initial_poses=None, initial_landmarks: F64 | None = None):
    """Steps 1-4: the graph without its stem factors, initial values (``initial_poses`` warm-starts a
    re-association round), the motion model, and the smooth prior's transitions (None for independent
    anchors). Every factor is evaluated in C++."""
    import gtsam
    from gtsam.symbol_shorthand import L, X

    n = len(trajectory)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    input_poses = _poses_from_trajectory(gtsam, trajectory)
    # 1. Nodes: one Pose3 per trajectory sample.
    start = initial_poses if initial_poses is not None else input_poses
    for i in range(n):
        values.insert(X(i), start[i])
    # 2. Motion factors: relative motion of the input, random-walk noise [rot x, y, z, trans x, y, z].
    motion = motion_model(trajectory, cfg)
    dt = np.diff(trajectory.time_s)
    shared_dt = float(np.median(dt))
    dens = edge_densities(trajectory, motion, cfg)
    # Densities are grouped in steps of 5 %: a few hundred noise models serve 10^5 edges.
    level = np.round(np.log(dens) / np.log(1.05)).astype(np.int64)
    cache: dict = {}
    for i in range(n - 1):
        key = (*level[i], round(float(dt[i]) / shared_dt, 2))
        noise = cache.get(key)
        if noise is None:
            noise = cache[key] = gtsam.noiseModel.Diagonal.Sigmas(1.05 ** level[i].astype(float) * np.sqrt(dt[i]))
        graph.add(gtsam.BetweenFactorPose3(X(i), X(i + 1), input_poses[i].between(input_poses[i + 1]), noise))
    # 3. Where the trajectory really is: the GNSS-IMU error as a smooth process scaled by the reported
    #    1-σ (default), or independent absolute anchors at gnss_rate_hz, weak and robust.
    if cfg.gnss_error_model == "smooth":
        knots = error_knots(n, trajectory.time_s, constraints.node, cfg.error_knot_interval_s)
        transitions = _add_smooth_error_prior(gtsam, graph, values, trajectory, input_poses, start, knots, cfg)
    else:
        _add_independent_anchors(gtsam, graph, trajectory, input_poses, shared_dt, cfg)
        transitions = None
    # 4. Landmarks. Priors: the radius near the observations' own arc fits (two opposite arcs offset
    #    along the line of sight fit a bigger circle just as well), the lean the passes show, and a
    #    taper of a few millimetres per metre at most.
    lms = constraints.landmark_init if initial_landmarks is None else initial_landmarks
    lean_prior = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e3, 1e3, cfg.radius_prior_sigma_m,
                                                            cfg.lean_prior_sigma, cfg.lean_prior_sigma,
                                                            cfg.taper_prior_sigma]))
    for j in range(constraints.n_landmarks):
        values.insert(L(j), np.asarray(lms[j], dtype=np.float64))
        graph.add(gtsam.PriorFactorVector(L(j), np.asarray(constraints.landmark_init[j], dtype=np.float64), lean_prior))
    # 5. The stem factors (and the error prior's robust transitions) are linearised by the
    #    optimizer's outer loop (:func:`optimize`).
    return graph, values, motion, transitions


def stand_placement(gtsam, graph, values, nodes: I64) -> dict:
    """Posterior 1-σ of the stand's common shift (x, y, metres) and turn (degrees about the vertical).

    The block the stems make can move and turn as a whole at the cost of the GNSS-IMU prior alone, so
    its placement is as good as that prior says: the mean of the poses ``nodes`` (spread over the
    stand), mapped to world x, y and heading, with the joint marginal covariance of those poses.
    Pose3 tangents are [ω, v] in the body frame: world xy = R[:2] v, world heading = R[2] ω.
    """
    from gtsam.symbol_shorthand import X

    nodes = np.unique(np.asarray(nodes, np.int64))
    keys = gtsam.KeyVector([X(int(i)) for i in nodes])
    t0 = time.perf_counter()
    joint = gtsam.Marginals(graph, values).jointMarginalCovariance(keys).fullMatrix()
    A = np.zeros((3, 6 * len(nodes)))
    for k, i in enumerate(nodes):
        R = values.atPose3(X(int(i))).rotation().matrix()
        A[:2, 6 * k + 3:6 * k + 6] = R[:2] / len(nodes)
        A[2, 6 * k:6 * k + 3] = R[2] / len(nodes)
    cov = A @ joint @ A.T
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return {"shift_sigma_m": [round(float(sig[0]), 4), round(float(sig[1]), 4)],
            "turn_sigma_deg": round(float(np.degrees(sig[2])), 4), "poses": int(len(nodes)),
            "seconds": round(time.perf_counter() - t0, 2)}


def _run_with_big_stack(fn, stack_mb: int = 512):
    """Run ``fn`` in a thread with a large stack: GTSAM's elimination recurses deeply on long chains."""
    out: dict = {}

    def target():
        try:
            out["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
            out["error"] = exc

    old = threading.stack_size()
    threading.stack_size(stack_mb * 1024 * 1024)
    try:
        th = threading.Thread(target=target, name="forestslam-optimize")
        th.start()
        th.join()
    finally:
        threading.stack_size(old)
    if "error" in out:
        raise out["error"]
    return out["value"]


def _pose_arrays(gtsam, values) -> tuple[F64, F64]:
    """(n, 3, 3) rotations and (n, 3) translations of every pose in ``values``, in key order."""
    m = gtsam.utilities.extractPose3(values)
    return m[:, :9].reshape(-1, 3, 3), m[:, 9:]


def optimize(trajectory: Trajectory, constraints: StemConstraints, cfg: GraphConfig,
             initial_poses=None, initial_landmarks: F64 | None = None,
             kernel_m: float | None = None, coarse: bool = False,
             placement_nodes: I64 | None = None) -> tuple[GraphResult, list]:
    """Build the graph and solve it: the poses and landmarks that make every stem one circle.

    An outer loop of iteratively reweighted least squares: the stem terms (nonlinear and robust) are
    linearised in numpy at the current estimate (:func:`linearize_stem_terms`), Levenberg–Marquardt
    solves the whole 200 Hz graph with them in C++, and this repeats until no pose moves by more than
    ``graph.convergence_m`` (or ``graph.max_iterations`` times). Python never runs inside the solver,
    so a solve costs what GTSAM's elimination costs.

    ``coarse`` uses each observation's own circle-fit centre instead of its points (it must sit on
    the landmark's axis): convex enough to pull passes decimetres apart together, where the circle
    residuals of a 10-20 cm stem would stall in a local minimum. ``kernel_m`` is the RMS residual of
    an observation beyond which it loses weight; wide in the first round and tight later (default
    ``graph.observation_kernel_m``).

    ``placement_nodes`` (poses spread over the stand): also the posterior 1-σ of the stand's common
    shift and turn, from the graph's marginal covariance (:func:`stand_placement`), in the stats.

    Returns the result and the optimised gtsam poses (for warm starts).
    """
    import gtsam
    from gtsam.symbol_shorthand import L, X

    t0 = time.perf_counter()
    base, values, motion, transitions = build_graph(trajectory, constraints, cfg, initial_poses, initial_landmarks)
    kernel_m = cfg.observation_kernel_m if kernel_m is None else kernel_m
    t_build = time.perf_counter() - t0
    # With the stems linearised, each solve is nearly linear: Gauss-Newton converges in a few steps and
    # costs one elimination each; Levenberg-Marquardt takes over if a step ever raises the error.
    params_gn, params_lm = gtsam.GaussNewtonParams(), gtsam.LevenbergMarquardtParams()
    for params in (params_gn, params_lm):
        params.setOrderingType("METIS")  # COLAMD on a 100k+ chain recurses past the default stack
        params.setMaxIterations(cfg.lm_iterations)
        params.setRelativeErrorTol(cfg.relative_error_tol)
    nodes = constraints.node
    t1 = time.perf_counter()
    initial_error = final_error = float("nan")
    inner = 0
    step = float("inf")
    R_all, t_all = _pose_arrays(gtsam, values)
    heights = stem_heights(trajectory, constraints)
    for outer in range(1, cfg.max_iterations + 1):
        landmarks = np.array([values.atVector(L(j)) for j in range(constraints.n_landmarks)]).reshape(-1, LANDMARK_DIM)
        terms = linearize_stem_terms(R_all[nodes], t_all[nodes], landmarks, constraints, heights, cfg, kernel_m,
                                     coarse)
        graph = base.clone()
        for f in _stem_factors(gtsam, terms, constraints, values):
            graph.add(f)
        if transitions is not None:
            from gtsam.symbol_shorthand import S

            states = np.array([values.atVector(S(j)) for j in range(len(transitions.A_a) + 1)])
            prior_factors, jumps = transitions.factors(gtsam, states, cfg.gnss_huber_k)
            for f in prior_factors:
                graph.add(f)
        if constraints.control is not None:
            for f in constraints.control.factors(gtsam, landmarks):
                graph.add(f)
        if outer == 1:
            initial_error = float(graph.error(values))

        if outer == 1:
            # One METIS ordering per round: the graph's structure is the same in every relinearisation.
            ordering = gtsam.Ordering.MetisNonlinearFactorGraph(graph)
            params_gn.setOrdering(ordering)
            params_lm.setOrdering(ordering)

        def solve(graph=graph, values=values):
            # The optimizers know the error before and after: no extra pass over ~10^5 factors for it.
            if cfg.solver == "gauss_newton":
                opt = gtsam.GaussNewtonOptimizer(graph, values, params_gn)
                start_error = opt.error()
                out = opt.optimize()
                if opt.error() <= start_error:
                    return out, opt.iterations(), opt.error()
            opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params_lm)
            out = opt.optimize()
            return out, opt.iterations(), opt.error()

        values, iterations, final_error = _run_with_big_stack(solve)
        inner += int(iterations)
        final_error = float(final_error)
        if not np.isfinite(final_error):
            raise OptimizationError(f"the optimization diverged (error {final_error}); "
                                    "check the trajectory's 1-sigma columns and the [graph] section")
        R_new, t_new = _pose_arrays(gtsam, values)
        step = float(np.max(np.linalg.norm(t_new - t_all, axis=1)))
        R_all, t_all = R_new, t_new
        logger.debug("relinearisation %d: %d LM iterations, error %.4g, largest pose update %.2e m",
                     outer, iterations, final_error, step)
        # The coarse round only has to bring the passes within the next, tighter gate.
        if step < cfg.convergence_m * (COARSE_CONVERGENCE_FACTOR if coarse else 1.0):
            break
    t_solve = time.perf_counter() - t1
    placement = (_run_with_big_stack(lambda: stand_placement(gtsam, graph, values, placement_nodes))
                 if placement_nodes is not None and len(placement_nodes) else None)
    n = len(trajectory)
    poses = [values.atPose3(X(i)) for i in range(n)]
    from scipy.spatial.transform import Rotation

    quat = Rotation.from_matrix(R_all).as_quat()
    landmarks = np.array([values.atVector(L(j)) for j in range(constraints.n_landmarks)]).reshape(-1, LANDMARK_DIM)
    stats = {"poses": n, "landmarks": constraints.n_landmarks, "observations": constraints.n_observations,
             "factors": int(graph.size()), "initial_error": initial_error, "final_error": final_error,
             "relinearisations": outer, "iterations": inner, "last_update_m": step,
             "observation_rms_m": {"median": float(np.median(terms.rms_m)) if len(terms.rms_m) else None,
                                   "p90": float(np.percentile(terms.rms_m, 90)) if len(terms.rms_m) else None},
             "observations_downweighted": int(np.count_nonzero(terms.weight < 0.5)),
             "error_transitions_downweighted": jumps if transitions is not None else None,
             "control_ties": len(constraints.control.landmark) if constraints.control is not None else 0,
             "build_s": round(t_build, 3), "solve_s": round(t_solve, 3)}
    if placement is not None:
        stats["stand_placement"] = placement
    logger.info("graph: %d poses, %d factors, error %.4g -> %.4g, %d relinearisations, %d LM iterations (%.1f s)",
                n, stats["factors"], initial_error, final_error, outer, inner, t_solve)
    return GraphResult(trajectory.with_poses(t_all, quat), landmarks, motion, stats), poses


__all__ = ["ControlPriors", "GraphResult", "MotionModel", "StemConstraints", "StemTerms", "build_graph",
           "linearize_stem_terms", "motion_model", "optimize", "smooth_error_transition"]
