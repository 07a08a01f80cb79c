"""Stem landmarks and their circle terms: what every associated stem demands of the poses that saw it.

A landmark is a stem's circle at a reference height, with lean and taper (cx, cy, r, lean_x, lean_y,
taper), so that every band of the stem column agrees. Every inlier point of an observation, held in
the body frame of its pose, must lie on that circle seen from above: per-point Huber weights, and a
Cauchy kernel per observation so one wrong association cannot bend the trajectory. The terms are
linearised here in numpy at the current estimate (:func:`linearize_stem_terms`) and handed to GTSAM as
linear factors (:func:`stem_factors`): no Python runs inside GTSAM.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..config import GraphConfig
from ..geometry.pose import Trajectory
from .robust import cauchy_weights, huber_sqrt_weights

logger = logging.getLogger(__name__)

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

LANDMARK_DIM = 6  # cx, cy, r, lean_x, lean_y, taper


BLOCK_DIM = 6 + LANDMARK_DIM  # one observation: its pose tangent and its landmark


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
    shows it (see :func:`forestslam.backend.control.control_tie`): the landmark's lean, fitted on a half-metre slice, is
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
        w = huber_sqrt_weights(norm, self.huber_k)
        unit = gtsam.noiseModel.Unit.Create(2)
        select = np.zeros((2, LANDMARK_DIM))
        select[0, 0] = select[1, 1] = 1.0
        out = []
        for j, target, s, wi in zip(self.landmark, self.xy_m, self.sigma_m, w):
            lin_point = gtsam.Values()
            lin_point.insert(L(int(j)), np.zeros(LANDMARK_DIM))  # linear in the landmark: exact anywhere
            out.append(
                gtsam.LinearContainerFactor(
                    gtsam.JacobianFactor(L(int(j)), (wi / s) * select, (wi / s) * target, unit), lin_point
                )
            )
        return out


def circle_residuals(pose_R: F64, pose_t: F64, lm: F64, dz_m, p_body: F64, want_jacobians: bool):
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
    gR = np.einsum("ni,nij->nj", u, R[:, :2, :])  # (n, 3) = de/dv
    J_pose = np.empty((len(e), 6))
    J_pose[:, 3:] = gR
    J_pose[:, :3] = np.cross(p_body, gR)  # de/dω = -gR·[p]x = p × gR
    J_lm = np.empty((len(e), LANDMARK_DIM))
    J_lm[:, :2] = -u
    J_lm[:, 2] = -1.0
    J_lm[:, 3:5] = -u * dz[:, None]
    J_lm[:, 5] = -dz
    return e, J_pose, J_lm


def centre_residuals(pose_R: F64, pose_t: F64, lm: F64, dz_m: F64, c_body: F64):
    """Horizontal offsets (m, 2) of observations' fitted centres from their landmark axes, and Jacobians
    (m, 2, 6) and (m, 2, 5); one pose, landmark, centre and fixed height ``dz_m`` per observation."""
    q = np.einsum("mij,mj->mi", pose_R, c_body) + pose_t
    lean = lm[:, 3:5]
    e = q[:, :2] - lm[:, :2] - dz_m[:, None] * lean
    m = len(e)
    gR = pose_R[:, :2, :]  # de/dv: the horizontal rows of R
    J_pose = np.concatenate([np.cross(c_body[:, None, :], gR), gR], axis=2)  # rows: c × (g_k R), g_k R
    J_lm = np.zeros((m, 2, LANDMARK_DIM))
    J_lm[:, 0, 0] = J_lm[:, 1, 1] = -1.0
    J_lm[:, 0, 3] = J_lm[:, 1, 4] = -dz_m
    return e, J_pose, J_lm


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
    input trajectory places them (fixed: see :func:`circle_residuals`)."""
    c = constraints
    R = trajectory.rotations[c.node].as_matrix()
    t = trajectory.xyz_m[c.node]
    z_ref = c.landmark_z_ref_m[c.landmark]
    obs = np.repeat(np.arange(c.n_observations), np.diff(c.offsets))
    z_pts = np.einsum("nj,nj->n", R[obs, 2, :], c.points_body_m) + t[obs, 2]
    z_ctr = np.einsum("mj,mj->m", R[:, 2, :], c.centre_body_m) + t[:, 2]
    return z_pts - z_ref[obs], z_ctr - z_ref


def linearize_stem_terms(
    pose_R: F64,
    pose_t: F64,
    landmarks: F64,
    constraints: StemConstraints,
    heights: tuple[F64, F64],
    cfg: GraphConfig,
    kernel_m: float,
    coarse: bool,
) -> StemTerms:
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
        e, Jp, Jl = centre_residuals(pose_R, pose_t, lm, dz_centres, c.centre_body_m)
        A = np.concatenate([Jp, Jl], axis=2) / cfg.centre_sigma_m  # (m, 2, 12)
        r = e / cfg.centre_sigma_m
        norm = np.sqrt(np.einsum("mk,mk->m", r, r))
        w = huber_sqrt_weights(norm, kernel_m / cfg.centre_sigma_m) ** 2  # Huber on the centre
        info = np.einsum("mki,mkj->mij", A, A) * w[:, None, None]
        vec = -np.einsum("mki,mk->mi", A, r) * w[:, None]
        const = np.einsum("mk,mk->m", r, r) * w
        return StemTerms(info, vec, const, np.sqrt(np.einsum("mk,mk->m", e, e)), w)
    counts = np.diff(c.offsets)
    obs_of_point = np.repeat(np.arange(m), counts)
    e, Jp, Jl = circle_residuals(
        pose_R[obs_of_point], pose_t[obs_of_point], lm[obs_of_point], dz_points, c.points_body_m, True
    )
    n_eff = np.minimum(counts, cfg.max_points_per_observation)
    sigma = cfg.point_sigma_m * np.sqrt(counts / np.maximum(n_eff, 1))
    hub = huber_sqrt_weights(e, cfg.point_huber_m) / sigma[obs_of_point]
    rw = e * hub
    whitened = np.sqrt(np.bincount(obs_of_point, rw * rw, minlength=m))
    weight = cauchy_weights(whitened, np.sqrt(n_eff) * kernel_m / cfg.point_sigma_m)
    scale = hub * np.sqrt(weight[obs_of_point])
    A = np.concatenate([Jp, Jl], axis=1) * scale[:, None]  # (N, 12)
    b = -e * scale
    info = np.empty((m, BLOCK_DIM, BLOCK_DIM))
    vec = np.empty((m, BLOCK_DIM))
    for o in range(m):  # one 12×12 block each
        sl = slice(c.offsets[o], c.offsets[o + 1])
        info[o] = A[sl].T @ A[sl]
        vec[o] = A[sl].T @ b[sl]
    const = np.bincount(obs_of_point, b * b, minlength=m)
    rms = np.sqrt(np.bincount(obs_of_point, e * e, minlength=m) / np.maximum(counts, 1))
    # const: with weights bincount gives floats, where numpy's stub says integers.
    return StemTerms(info, vec, const, rms, weight)  # type: ignore[arg-type]


def stem_factors(gtsam, terms: StemTerms, constraints: StemConstraints, values) -> list:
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
