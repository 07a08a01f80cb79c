"""The pose graph (GTSAM): a 200 Hz chain of poses, weak GNSS anchors, stems that must look circular.

Built as numbered steps, as the GTSAM examples do:

1. one ``Pose3`` node per trajectory sample, initialised with the input trajectory;
2. motion factors between consecutive poses: the input's relative motion, with a random-walk noise
   whose density comes from the data (the trajectory's own 1-σ columns over the drift time scale);
3. absolute (GNSS-IMU) anchors at a low rate, weak and robust, because GNSS errors are correlated;
4. one landmark per associated stem: circle centre, radius and lean (cx, cy, r, lean_x, lean_y);
5. circularity factors: every point of an observation, held in the body frame of its pose, must lie on
   the landmark's circle seen from above; per-point Huber weights inside the factor, a Cauchy kernel
   over the whole factor so one wrong association cannot bend the trajectory.

GTSAM's CamelCase stays in this module.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .config import GraphConfig
from .errors import OptimizationError
from .pose import Trajectory

logger = logging.getLogger(__name__)

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
LANDMARK_DIM = 5  # cx, cy, r, lean_x, lean_y


@dataclass(frozen=True)
class StemConstraints:
    """Associated observations, ready for the graph (CSR layout over their points).

    node : (m,) trajectory sample each observation is attached to.
    landmark : (m,) landmark index of each observation.
    offsets : (m + 1,) start of each observation's points in ``points_body_m``.
    points_body_m : (N, 3) points in the body frame of the node's *input* pose.
    landmark_init : (k, 5) cx, cy, r, lean_x, lean_y in the local world frame; r is also the radius
        prior (the observations' own circle fits agree on it).
    landmark_z_ref_m : (k,) height at which (cx, cy) is the centre (lean is per metre from there).
    centre_body_m : (m, 3) each observation's own circle-fit centre (at its points' mean height), in
        the body frame of its node; used by the coarse first round.
    """

    node: I64
    landmark: I64
    offsets: I64
    points_body_m: F64
    landmark_init: F64
    landmark_z_ref_m: F64
    centre_body_m: F64

    @property
    def n_observations(self) -> int:
        return int(self.node.shape[0])

    @property
    def n_landmarks(self) -> int:
        return int(self.landmark_init.shape[0])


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
    landmarks: F64              # (k, 5)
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
    root_tau = np.sqrt(cfg.drift_time_s) / cfg.motion_stiffness
    return MotionModel(max(sig_xy, 0.01) / root_tau, max(sig_z, 0.005) / root_tau,
                       max(sig_yaw, 0.005) / root_tau, max(sig_rp, 0.001) / root_tau, source)


def _circle_residuals(pose_R: F64, pose_t: F64, lm: F64, z_ref: float, p_body: F64, want_jacobians: bool):
    """Per-point distance from the landmark circle, and its Jacobians (pose tangent [ω, v], landmark)."""
    q = p_body @ pose_R.T + pose_t
    lean = lm[3:5]
    dz = q[:, 2] - z_ref
    d = q[:, :2] - lm[:2] - dz[:, None] * lean
    dist = np.sqrt(np.einsum("ij,ij->i", d, d))
    e = dist - lm[2]
    if not want_jacobians:
        return e, None, None
    u = d / np.maximum(dist, 1e-12)[:, None]
    # de/dq = [u_x, u_y, -u·lean]; dq/dω = -R [p]x, dq/dv = R (GTSAM's right perturbation T·Exp(ξ)).
    g = np.column_stack([u, -(u @ lean)])
    gR = g @ pose_R                                  # (n, 3) = de/dv
    J_pose = np.empty((len(e), 6))
    J_pose[:, 3:] = gR
    J_pose[:, :3] = np.cross(p_body, gR)             # de/dω = -gR·[p]x = p × gR
    J_lm = np.empty((len(e), LANDMARK_DIM))
    J_lm[:, :2] = -u
    J_lm[:, 2] = -1.0
    J_lm[:, 3:] = -u * dz[:, None]
    return e, J_pose, J_lm


def _centre_residuals(pose_R: F64, pose_t: F64, lm: F64, z_ref: float, c_body: F64, want_jacobians: bool):
    """Horizontal offset of an observation's fitted centre from the landmark axis, and Jacobians."""
    q = pose_R @ c_body + pose_t
    lean = lm[3:5]
    dz = q[2] - z_ref
    e = q[:2] - lm[:2] - dz * lean
    if not want_jacobians:
        return e, None, None
    g = np.array([[1.0, 0.0, -lean[0]], [0.0, 1.0, -lean[1]]])   # de/dq
    gR = g @ pose_R
    J_pose = np.hstack([np.cross(c_body, gR), gR])                # rows: de_k/dω = c × (g_k R)
    J_lm = np.zeros((2, LANDMARK_DIM))
    J_lm[:, :2] = -np.eye(2)
    J_lm[:, 3:] = -dz * np.eye(2)
    return e, J_pose, J_lm


def _huber_sqrt_weights(e: F64, k: float) -> F64:
    a = np.abs(e)
    return np.sqrt(np.where(a <= k, 1.0, k / np.maximum(a, 1e-12)))


def circle_factor_error(values_pose, values_landmark: F64, z_ref: float, p_body: F64, huber_m: float,
                        want_jacobians: bool):
    """Error vector of one circularity factor (reweighted per point) and its Jacobians."""
    R = values_pose.rotation().matrix()
    t = values_pose.translation()
    e, J_pose, J_lm = _circle_residuals(R, t, values_landmark, z_ref, p_body, want_jacobians)
    w = _huber_sqrt_weights(e, huber_m)
    if want_jacobians:
        return e * w, J_pose * w[:, None], J_lm * w[:, None]
    return e * w, None, None


def _make_circle_factor(gtsam, pose_key: int, lm_key: int, z_ref: float, p_body: F64, noise, huber_m: float):
    p_body = np.ascontiguousarray(p_body)

    def error(this, values, H):
        want = H is not None
        e, J_pose, J_lm = circle_factor_error(values.atPose3(pose_key), values.atVector(lm_key), z_ref,
                                              p_body, huber_m, want)
        if want:
            H[0] = J_pose
            H[1] = J_lm
        return e

    return gtsam.CustomFactor(noise, [pose_key, lm_key], error)


def _make_centre_factor(gtsam, pose_key: int, lm_key: int, z_ref: float, c_body: F64, noise):
    c_body = np.ascontiguousarray(c_body, dtype=np.float64)

    def error(this, values, H):
        pose = values.atPose3(pose_key)
        e, J_pose, J_lm = _centre_residuals(pose.rotation().matrix(), pose.translation(), values.atVector(lm_key),
                                            z_ref, c_body, H is not None)
        if H is not None:
            H[0] = J_pose
            H[1] = J_lm
        return e

    return gtsam.CustomFactor(noise, [pose_key, lm_key], error)


def _add_gauss_markov_anchors(gtsam, graph, values, trajectory, input_poses, start_poses, anchors, sig_xyz, cfg,
                              huber) -> None:
    """GNSS position anchors with the GNSS error as a first-order Gauss-Markov state per anchor.

    g_k = t(X_k) + b_k + white noise, b_{k+1} = φ b_k + w_k with φ = exp(-Δt/τ) and w_k sized so that
    every b_k has the reported 1-σ as its spread. Correlated errors then add up to one measurement per
    correlation time, not one per anchor: decimetres under canopy cannot outvote the road's centimetres.
    """
    from gtsam.symbol_shorthand import B, X

    t = trajectory.time_s[anchors]
    g = trajectory.xyz_m[anchors]
    sig = np.maximum(sig_xyz, cfg.gnss_sigma_floor_m)
    white = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Isotropic.Sigma(3, cfg.gnss_white_sigma_m))
    for k, a in enumerate(anchors):
        values.insert(B(k), np.asarray(g[k] - start_poses[a].translation(), dtype=np.float64))
        graph.add(_make_anchor_factor(gtsam, X(int(a)), B(k), g[k], white))
    graph.add(gtsam.PriorFactorVector(B(0), np.zeros(3), gtsam.noiseModel.Diagonal.Sigmas(sig[0])))
    for k in range(len(anchors) - 1):
        phi = float(np.exp(-(t[k + 1] - t[k]) / cfg.drift_time_s))
        # Non-stationary: the link carries the later anchor's spread.
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.maximum(sig[k + 1] * np.sqrt(1 - phi ** 2), 1e-4))
        graph.add(_make_markov_factor(gtsam, B(k), B(k + 1), phi, noise))


def _make_anchor_factor(gtsam, pose_key: int, bias_key: int, gnss_m: F64, noise):
    gnss_m = np.asarray(gnss_m, dtype=np.float64)

    def error(this, values, H):
        pose = values.atPose3(pose_key)
        e = pose.translation() + values.atVector(bias_key) - gnss_m
        if H is not None:
            H[0] = np.hstack([np.zeros((3, 3)), pose.rotation().matrix()])  # d t(T·Exp(ξ)) / dξ
            H[1] = np.eye(3)
        return e

    return gtsam.CustomFactor(noise, [pose_key, bias_key], error)


def _make_markov_factor(gtsam, key_a: int, key_b: int, phi: float, noise):
    def error(this, values, H):
        if H is not None:
            H[0] = -phi * np.eye(3)
            H[1] = np.eye(3)
        return values.atVector(key_b) - phi * values.atVector(key_a)

    return gtsam.CustomFactor(noise, [key_a, key_b], error)


def _poses_from_trajectory(gtsam, trajectory: Trajectory):
    R = trajectory.rotations.as_matrix()
    return [gtsam.Pose3(gtsam.Rot3(R[i]), trajectory.xyz_m[i]) for i in range(len(trajectory))]


def build_graph(trajectory: Trajectory, constraints: StemConstraints, cfg: GraphConfig,
                initial_poses=None, initial_landmarks: F64 | None = None, kernel_m: float | None = None,
                coarse: bool = False):
    """The factor graph and initial values; ``initial_poses`` warm-starts a re-association round.

    ``coarse`` replaces the circularity factors by centre factors (each observation's own circle-fit
    centre must sit on the landmark's axis): convex enough to pull passes decimetres apart together,
    where the circle residuals of a 10-20 cm stem would stall in a local minimum.

    ``kernel_m`` is the residual (metres, RMS over an observation) beyond which an observation loses
    weight (Cauchy); wide in the first round, when the drift still offsets passes by decimetres, and
    tight later (default ``graph.observation_kernel_m``).
    """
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
    rp = np.radians(motion.roll_pitch_deg_per_sqrt_s)
    yaw = np.radians(motion.heading_deg_per_sqrt_s)
    dens = np.array([rp, rp, yaw, motion.position_m_per_sqrt_s, motion.position_m_per_sqrt_s,
                     motion.vertical_m_per_sqrt_s])
    shared_dt = float(np.median(dt))
    shared = gtsam.noiseModel.Diagonal.Sigmas(dens * np.sqrt(shared_dt))
    for i in range(n - 1):
        noise = shared if abs(dt[i] - shared_dt) < 0.01 * shared_dt else \
            gtsam.noiseModel.Diagonal.Sigmas(dens * np.sqrt(dt[i]))
        graph.add(gtsam.BetweenFactorPose3(X(i), X(i + 1), input_poses[i].between(input_poses[i + 1]), noise))
    # 3. Absolute anchors: weak (correlated GNSS errors), robust (jumps), at gnss_rate_hz.
    step = max(1, int(round(1.0 / (cfg.gnss_rate_hz * shared_dt))))
    anchors = np.arange(0, n, step)
    if anchors[-1] != n - 1:
        anchors = np.append(anchors, n - 1)
    sig_xyz = (trajectory.sigma_xyz_m[anchors] if trajectory.sigma_xyz_m is not None
               else np.tile([cfg.default_sigma_xy_m, cfg.default_sigma_xy_m, cfg.default_sigma_z_m], (len(anchors), 1)))
    sig_rpy = (trajectory.sigma_rpy_deg[anchors] if trajectory.sigma_rpy_deg is not None
               else np.tile([cfg.default_sigma_roll_pitch_deg] * 2 + [cfg.default_sigma_yaw_deg], (len(anchors), 1)))
    huber = gtsam.noiseModel.mEstimator.Huber.Create(cfg.gnss_huber_k)
    if cfg.gnss_error_model == "gauss_markov":
        _add_gauss_markov_anchors(gtsam, graph, values, trajectory, input_poses, start, anchors, sig_xyz, cfg, huber)
        sig_xyz = np.full_like(sig_xyz, 1e3)  # positions are anchored through the bias states
    else:
        sig_xyz = np.maximum(sig_xyz * cfg.gnss_sigma_scale, cfg.gnss_sigma_floor_m)
    sig_rpy = np.maximum(np.radians(sig_rpy) * cfg.gnss_sigma_scale, np.radians(0.001))
    for a, sx, sr in zip(anchors, sig_xyz, sig_rpy):
        noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Diagonal.Sigmas(np.concatenate([sr, sx])))
        graph.add(gtsam.PriorFactorPose3(X(int(a)), input_poses[a], noise))
    # 4. Landmarks. Priors: the radius near the observations' own arc fits (two opposite arcs offset
    #    along the line of sight fit a bigger circle just as well), and little lean.
    lms = constraints.landmark_init if initial_landmarks is None else initial_landmarks
    lean_prior = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e3, 1e3, cfg.radius_prior_sigma_m,
                                                            cfg.lean_prior_sigma, cfg.lean_prior_sigma]))
    for j in range(constraints.n_landmarks):
        values.insert(L(j), np.asarray(lms[j], dtype=np.float64))
        graph.add(gtsam.PriorFactorVector(L(j), np.asarray(constraints.landmark_init[j], dtype=np.float64), lean_prior))
    # 5. Circularity factors, weighted per observation: at most max_points_per_observation effective points.
    kernel_m = cfg.observation_kernel_m if kernel_m is None else kernel_m
    if coarse:
        huber_c = gtsam.noiseModel.mEstimator.Huber.Create(kernel_m / cfg.centre_sigma_m)
        noise = gtsam.noiseModel.Robust.Create(huber_c, gtsam.noiseModel.Isotropic.Sigma(2, cfg.centre_sigma_m))
        for o in range(constraints.n_observations):
            j = int(constraints.landmark[o])
            graph.add(_make_centre_factor(gtsam, X(int(constraints.node[o])), L(j),
                                          float(constraints.landmark_z_ref_m[j]), constraints.centre_body_m[o], noise))
        return graph, values, motion
    for o in range(constraints.n_observations):
        pts = constraints.points_body_m[constraints.offsets[o]:constraints.offsets[o + 1]]
        n_eff = min(len(pts), cfg.max_points_per_observation)
        sigma = cfg.point_sigma_m * np.sqrt(len(pts) / n_eff)
        # Whitened factor error is sqrt(n_eff)·rms/σ_pt: the kernel acts at rms ≈ kernel_m.
        cauchy = gtsam.noiseModel.mEstimator.Cauchy.Create(np.sqrt(n_eff) * kernel_m / cfg.point_sigma_m)
        noise = gtsam.noiseModel.Robust.Create(cauchy, gtsam.noiseModel.Isotropic.Sigma(len(pts), sigma))
        j = int(constraints.landmark[o])
        graph.add(_make_circle_factor(gtsam, X(int(constraints.node[o])), L(j),
                                      float(constraints.landmark_z_ref_m[j]), pts, noise, cfg.point_huber_m))
    return graph, values, motion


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


def optimize(trajectory: Trajectory, constraints: StemConstraints, cfg: GraphConfig,
             initial_poses=None, initial_landmarks: F64 | None = None,
             kernel_m: float | None = None, coarse: bool = False) -> tuple[GraphResult, list]:
    """Build and optimise the graph. Returns the result and the optimised gtsam poses (for warm starts)."""
    import gtsam
    from gtsam.symbol_shorthand import L, X

    t0 = time.perf_counter()
    graph, values, motion = build_graph(trajectory, constraints, cfg, initial_poses, initial_landmarks, kernel_m,
                                        coarse)
    t_build = time.perf_counter() - t0
    params = gtsam.LevenbergMarquardtParams()
    params.setOrderingType("METIS")  # COLAMD on a 100k+ chain recurses past the default stack
    params.setMaxIterations(cfg.max_iterations)
    params.setRelativeErrorTol(cfg.relative_error_tol)
    initial_error = graph.error(values)
    t1 = time.perf_counter()

    def solve():
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        return opt.optimize(), opt.iterations()

    result, iterations = _run_with_big_stack(solve)
    t_solve = time.perf_counter() - t1
    final_error = graph.error(result)
    if not np.isfinite(final_error):
        raise OptimizationError(f"the optimization diverged (final error {final_error}); "
                                "check the trajectory's 1-sigma columns and the [graph] section")
    n = len(trajectory)
    poses = [result.atPose3(X(i)) for i in range(n)]
    xyz = np.array([p.translation() for p in poses])
    from scipy.spatial.transform import Rotation

    quat = Rotation.from_matrix(np.array([p.rotation().matrix() for p in poses])).as_quat()
    landmarks = np.array([result.atVector(L(j)) for j in range(constraints.n_landmarks)]).reshape(-1, LANDMARK_DIM)
    stats = {"poses": n, "landmarks": constraints.n_landmarks, "observations": constraints.n_observations,
             "factors": int(graph.size()), "initial_error": float(initial_error), "final_error": float(final_error),
             "iterations": int(iterations), "build_s": round(t_build, 3), "solve_s": round(t_solve, 3)}
    logger.info("graph: %d poses, %d factors, error %.4g -> %.4g in %d iterations (%.1f s)",
                n, stats["factors"], initial_error, final_error, iterations, t_solve)
    return GraphResult(trajectory.with_poses(xyz, quat), landmarks, motion, stats), poses


__all__ = ["GraphResult", "MotionModel", "StemConstraints", "build_graph", "circle_factor_error", "motion_model",
           "optimize"]
