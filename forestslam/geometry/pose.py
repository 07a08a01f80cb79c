"""Poses and trajectories: the rotation convention in one place, and interpolation at point times.

Conventions (as in the trajectory files):

* world frame: x east, y north, z up (metres, around a local origin, see :class:`Trajectory.origin_m`);
* body frame: x forward, y left, z up;
* attitude ``rpy_deg`` = (roll, pitch, yaw) in degrees with R_world_body = Rz(yaw) · Ry(pitch) · Rx(roll);
* quaternions are scalar-last ``quat_xyzw``, body→world, as scipy and the TUM format use them.

A point in the body frame maps to the world as ``p_world = R_world_body @ p_body + xyz_m``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba as nb
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from ..errors import InputFormatError

Times = NDArray[np.float64]  # (n,)  seconds
Points3 = NDArray[np.float64]  # (n, 3) metres
Quats = NDArray[np.float64]  # (n, 4) x, y, z, w

# Intrinsic Z-Y'-X'' with angles (yaw, pitch, roll) is exactly Rz(yaw)·Ry(pitch)·Rx(roll).
_EULER_SEQ = "ZYX"


def rotation_from_rpy_deg(rpy_deg: NDArray[np.float64]) -> Rotation:
    """Rotation(s) body→world from (roll, pitch, yaw) in degrees, shape (3,) or (n, 3).

    The same rotation as ``Rotation.from_euler("ZYX", (yaw, pitch, roll))``, built as the quaternion
    product q_z(yaw) ⊗ q_y(pitch) ⊗ q_x(roll) in closed form (scipy 1.17's from_euler is ~20× slower).
    """
    half = np.deg2rad(np.asarray(rpy_deg, dtype=np.float64)) / 2.0
    cr, cp, cy = np.cos(half[..., 0]), np.cos(half[..., 1]), np.cos(half[..., 2])
    sr, sp, sy = np.sin(half[..., 0]), np.sin(half[..., 1]), np.sin(half[..., 2])
    quat_xyzw = np.stack(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ],
        axis=-1,
    )
    return Rotation.from_quat(quat_xyzw)


def rpy_deg_from_rotation(rotation: Rotation) -> NDArray[np.float64]:
    """(roll, pitch, yaw) in degrees of body→world rotation(s); yaw in (-180, 180]."""
    return rotation.as_euler(_EULER_SEQ, degrees=True)[..., ::-1]


def _require_frozen_arrays(*arrays: np.ndarray | None) -> None:
    for a in arrays:
        if a is not None:
            a.setflags(write=False)


@dataclass(frozen=True)
class Trajectory:
    """A GNSS-IMU trajectory: one body→world pose per sample, sorted by time.

    Attributes
    ----------
    time_s : (n,) strictly increasing sample times, in the time base of ``time_base``.
    xyz_m : (n, 3) body origin in the world frame, relative to ``origin_m``.
    quat_xyzw : (n, 4) unit quaternions body→world.
    origin_m : (3,) the local origin added back to get map coordinates (e.g. EPSG:3067 metres).
    sigma_xyz_m : optional (n, 3) 1-σ of position as the solution reports it.
    sigma_rpy_deg : optional (n, 3) 1-σ of roll, pitch, yaw.
    """

    time_s: Times
    xyz_m: Points3
    quat_xyzw: Quats
    origin_m: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    sigma_xyz_m: Points3 | None = None
    sigma_rpy_deg: Points3 | None = None

    def __post_init__(self) -> None:
        # Copies: the arrays are frozen below, and freezing the caller's own arrays would surprise them.
        t = np.array(self.time_s, dtype=np.float64, order="C")
        xyz = np.array(self.xyz_m, dtype=np.float64, order="C")
        q = np.array(self.quat_xyzw, dtype=np.float64, order="C")
        n = t.shape[0] if t.ndim else 0
        if t.ndim != 1 or xyz.shape != (n, 3) or q.shape != (n, 4):
            raise ValueError(f"trajectory arrays disagree: time {t.shape}, xyz {xyz.shape}, quat {q.shape}")
        if n < 2:
            raise InputFormatError(f"a trajectory needs at least 2 poses, got {n}")
        for name, a in (("time", t), ("position", xyz), ("quaternion", q)):
            bad = np.flatnonzero(~np.all(np.isfinite(a.reshape(n, -1)), axis=1))
            if bad.size:
                raise InputFormatError(f"trajectory {name} of sample {bad[0]} is not finite (NaN or infinity)")
        if not np.all(np.diff(t) > 0):
            i = int(np.argmin(np.diff(t) > 0))
            raise InputFormatError(
                f"trajectory times must increase strictly: sample {i + 1} at {t[i + 1]:.6f} s follows {t[i]:.6f} s"
            )
        norm = np.linalg.norm(q, axis=1, keepdims=True)
        if np.any(norm < 1e-12):
            i = int(np.argmax(norm[:, 0] < 1e-12))
            raise InputFormatError(f"trajectory quaternion of sample {i} at {t[i]:.6f} s has zero norm")
        q = q / norm
        object.__setattr__(self, "time_s", t)
        object.__setattr__(self, "xyz_m", xyz)
        object.__setattr__(self, "quat_xyzw", q)
        object.__setattr__(self, "origin_m", np.array(self.origin_m, dtype=np.float64).reshape(3))
        for name in ("sigma_xyz_m", "sigma_rpy_deg"):
            s = getattr(self, name)
            if s is not None:
                s = np.array(s, dtype=np.float64, order="C")
                if s.shape != (n, 3):
                    raise ValueError(f"{name} must have shape ({n}, 3), got {s.shape}")
                object.__setattr__(self, name, s)
        _require_frozen_arrays(
            self.time_s, self.xyz_m, self.quat_xyzw, self.origin_m, self.sigma_xyz_m, self.sigma_rpy_deg
        )

    # --- construction -------------------------------------------------------------------------
    @classmethod
    def from_rpy(cls, time_s, xyz_m, rpy_deg, **kwargs) -> "Trajectory":
        """Build from (roll, pitch, yaw) degrees instead of quaternions."""
        return cls(time_s, xyz_m, rotation_from_rpy_deg(rpy_deg).as_quat(), **kwargs)

    # --- views --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def rotations(self) -> Rotation:
        return Rotation.from_quat(self.quat_xyzw)

    @property
    def rpy_deg(self) -> NDArray[np.float64]:
        return rpy_deg_from_rotation(self.rotations)

    @property
    def span_s(self) -> tuple[float, float]:
        return float(self.time_s[0]), float(self.time_s[-1])

    @property
    def rate_hz(self) -> float:
        """Median sampling rate."""
        return float(1.0 / np.median(np.diff(self.time_s)))

    def with_poses(self, xyz_m: Points3, quat_xyzw: Quats) -> "Trajectory":
        """Same times, origin and sigmas, new poses (e.g. the corrected trajectory)."""
        return Trajectory(self.time_s, xyz_m, quat_xyzw, self.origin_m, self.sigma_xyz_m, self.sigma_rpy_deg)

    def thinned(self, rate_hz: float) -> "Trajectory":
        """Every k-th sample (and the last), k such that the rate is at most ``rate_hz``; sigmas kept."""
        step = max(1, int(np.floor(self.rate_hz / rate_hz)))
        idx = np.unique(np.append(np.arange(0, len(self), step), len(self) - 1))

        def pick(a):
            return None if a is None else a[idx]

        return Trajectory(
            self.time_s[idx],
            self.xyz_m[idx],
            self.quat_xyzw[idx],
            self.origin_m,
            pick(self.sigma_xyz_m),
            pick(self.sigma_rpy_deg),
        )

    # --- interpolation ------------------------------------------------------------------------
    def interpolate(self, t: Times) -> tuple[Points3, Rotation]:
        """Poses at arbitrary times: linear in position, slerp in rotation.

        Vectorized: about a second per million times. ``t`` is (m,) seconds (a scalar is
        taken as one time); returns (m, 3) positions and m rotations. Raises :class:`InputFormatError`
        when any time lies outside the trajectory's span or is NaN.
        """
        t = np.asarray(t, dtype=np.float64)
        if t.ndim > 1:
            raise ValueError(f"interpolate takes a 1-D array of times, got shape {t.shape}")
        t = np.atleast_1d(t)
        t0, t1 = self.span_s
        inside = (t >= t0) & (t <= t1)  # False for NaN as well
        if not np.all(inside):
            outside = int(np.count_nonzero(~inside))
            finite = t[np.isfinite(t)]
            asked = f"asked {finite.min():.3f}–{finite.max():.3f} s" if finite.size else "asked no finite time"
            n_bad = t.size - finite.size
            raise InputFormatError(
                f"{outside} of {t.size} times lie outside the trajectory span {t0:.3f}–{t1:.3f} s "
                f"({asked}{f', {n_bad} NaN or infinite' if n_bad else ''})"
            )
        i = np.clip(np.searchsorted(self.time_s, t, side="right") - 1, 0, len(self) - 2)
        ta, tb = self.time_s[i], self.time_s[i + 1]
        w = (t - ta) / (tb - ta)
        xyz = self.xyz_m[i] + w[:, None] * (self.xyz_m[i + 1] - self.xyz_m[i])
        rot = slerp_quats(self.quat_xyzw[i], self.quat_xyzw[i + 1], w)
        return xyz, rot


def slerp_quats(qa: Quats, qb: Quats, w: Times) -> Rotation:
    """Element-wise slerp between rotation pairs at fractions ``w`` in [0, 1], along the shorter arc.

    ``qa``, ``qb`` are (m, 4) quaternions xyzw; computed as qa ⊗ (qa⁻¹ ⊗ qb)^w with plain numpy
    (scipy 1.17's Rotation product is far slower on millions of pairs).
    """
    qa = np.asarray(qa, dtype=np.float64)
    qb = np.asarray(qb, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    delta = _quat_multiply(qa * [-1.0, -1.0, -1.0, 1.0], qb)  # qa⁻¹ ⊗ qb, up to a positive scale
    delta[delta[:, 3] < 0] *= -1.0  # the same rotation, on the shorter arc
    sin_half = np.linalg.norm(delta[:, :3], axis=1)
    half_angle = np.arctan2(sin_half, delta[:, 3])
    axis = np.divide(delta[:, :3], sin_half[:, None], out=np.zeros_like(delta[:, :3]), where=sin_half[:, None] > 0)
    step = np.column_stack([axis * np.sin(w * half_angle)[:, None], np.cos(w * half_angle)])
    return Rotation.from_quat(_quat_multiply(qa, step))


def _quat_multiply(a: Quats, b: Quats) -> Quats:
    """Hamilton product a ⊗ b of (m, 4) xyzw quaternions."""
    ax, ay, az, aw = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    bx, by, bz, bw = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    return np.column_stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def transform_points(xyz_m: Points3, rotation: Rotation, points: Points3) -> Points3:
    """Apply per-point poses: ``R_i @ p_i + xyz_i``."""
    return rotation.apply(points) + xyz_m


def inverse_transform_points(xyz_m: Points3, rotation: Rotation, points: Points3) -> Points3:
    """Apply per-point inverse poses: ``R_iᵀ @ (p_i − xyz_i)``."""
    return rotation.apply(points - xyz_m, inverse=True)


@dataclass(frozen=True)
class CorrectionField:
    """The correction C(t) = T'(t)·T(t)⁻¹ between a trajectory and its corrected version, sampled at
    their common times as a world-frame rotation vector and a translation, linear in between.

    The correction varies over seconds; between 200 Hz samples it is linear far below a micrometre
    (checked against :func:`reproject_points` in the tests). Moving a point then costs a few dozen
    float operations in one compiled pass instead of two slerps and two rotations: what makes
    streaming tens of millions of points cheap (about 35 ns a point on one core).
    """

    time_s: Times
    rotvec: Points3  # (n, 3) rotation vector of R'·Rᵀ, world frame
    translation_m: Points3  # (n, 3) t' − R'·Rᵀ·t

    @classmethod
    def between(cls, source: "Trajectory", target: "Trajectory") -> "CorrectionField":
        if len(source) != len(target) or not np.array_equal(source.time_s, target.time_s):
            raise ValueError("a correction field needs two trajectories with the same timestamps")
        if not np.allclose(source.origin_m, target.origin_m):
            raise ValueError("a correction field needs trajectories around the same local origin")
        rc = target.rotations * source.rotations.inv()
        return cls(source.time_s, rc.as_rotvec(), target.xyz_m - rc.apply(np.array(source.xyz_m)))

    def apply_to_trajectory(self, trajectory: "Trajectory") -> "Trajectory":
        """T'(t) = C(t)·T(t) for every pose of ``trajectory`` (inside this field's span; times outside keep
        their pose): a correction found on a thinned trajectory carried to every sample."""
        t = trajectory.time_s
        inside = (t >= self.time_s[0]) & (t <= self.time_s[-1])
        rotvec = np.column_stack([np.interp(t, self.time_s, self.rotvec[:, k]) for k in range(3)])
        rotvec[~inside] = 0.0
        xyz = self.apply(trajectory.xyz_m, t)
        quat = (Rotation.from_rotvec(rotvec) * trajectory.rotations).as_quat()
        return trajectory.with_poses(xyz, quat)

    def apply(self, points: Points3, times_s: Times) -> Points3:
        """p' = C(t)·p for points georeferenced with the source trajectory.

        ``points`` (n, 3) metres, ``times_s`` (n,) seconds; returns a new (n, 3) array. Points whose
        time lies outside the span (or is NaN) come back unchanged. One compiled pass, without the GIL.
        """
        points = np.asarray(points, dtype=np.float64)
        t = np.asarray(times_s, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or t.shape != points.shape[:1]:
            raise ValueError(f"apply needs (n, 3) points and (n,) times, got {points.shape} and {t.shape}")
        out = np.empty(points.shape, dtype=np.float64)
        _apply_correction(self.time_s, self.rotvec, self.translation_m, points, t, out)
        return out


@nb.njit(cache=True, nogil=True)
def _apply_correction(time_s, rotvec, translation_m, points, times_s, out):  # pragma: no cover - numba
    """out = C(t)·p point by point: the correction interpolated at t, then Rodrigues' formula.

    Each float operation is that of the vectorized numpy form (searchsorted, einsum, np.cross), in the
    same order, so both give the same bits and a rewritten cloud the same bytes. Point times mostly
    increase, so the previous point's sample interval is tried first, then the next, then a binary search.
    """
    n = time_s.shape[0]
    t_first, t_last = time_s[0], time_s[n - 1]
    j = 0
    for k in range(points.shape[0]):
        t = times_s[k]
        p0, p1, p2 = points[k, 0], points[k, 1], points[k, 2]
        if not (t >= t_first and t <= t_last):  # also NaN
            out[k, 0], out[k, 1], out[k, 2] = p0, p1, p2
            continue
        if not (time_s[j] <= t and (t < time_s[j + 1] or j == n - 2)):
            if j + 2 < n and time_s[j + 1] <= t and (t < time_s[j + 2] or j + 1 == n - 2):
                j += 1
            else:  # the last sample at or before t, and never the last sample itself
                j = min(max(np.searchsorted(time_s, t, side="right") - 1, 0), n - 2)
        w = (t - time_s[j]) / (time_s[j + 1] - time_s[j])
        f0 = rotvec[j, 0] + w * (rotvec[j + 1, 0] - rotvec[j, 0])
        f1 = rotvec[j, 1] + w * (rotvec[j + 1, 1] - rotvec[j, 1])
        f2 = rotvec[j, 2] + w * (rotvec[j + 1, 2] - rotvec[j, 2])
        theta2 = (f0 * f0 + f2 * f2) + f1 * f1  # the order np.einsum sums (n, 3) rows in (x86-64 AVX2)
        # Rodrigues: p + a·(φ×p) + b·φ×(φ×p), with the series where θ is tiny (corrections are < 1°).
        if theta2 < 1e-8:
            a = 1.0 - theta2 / 6.0
            b = 0.5 - theta2 / 24.0
        else:
            theta = np.sqrt(theta2)
            a = np.sin(theta) / theta
            b = (1.0 - np.cos(theta)) / theta2
        c0, c1, c2 = f1 * p2 - f2 * p1, f2 * p0 - f0 * p2, f0 * p1 - f1 * p0
        d0, d1, d2 = f1 * c2 - f2 * c1, f2 * c0 - f0 * c2, f0 * c1 - f1 * c0
        for axis, (p, c, d) in enumerate(((p0, c0, d0), (p1, c1, d1), (p2, c2, d2))):
            tr = translation_m[j, axis] + w * (translation_m[j + 1, axis] - translation_m[j, axis])
            out[k, axis] = p + a * c + b * d + tr


def reproject_points(points: Points3, times_s: Times, source: Trajectory, target: Trajectory) -> Points3:
    """Move points georeferenced with ``source`` to ``target``: p' = T_target(t) · T_source(t)⁻¹ · p.

    Both trajectories must share the local origin (they do when one is a correction of the other).
    """
    if not np.allclose(source.origin_m, target.origin_m):
        raise ValueError("reproject_points needs trajectories around the same local origin")
    xyz_s, rot_s = source.interpolate(times_s)
    xyz_t, rot_t = target.interpolate(times_s)
    return transform_points(xyz_t, rot_t, inverse_transform_points(xyz_s, rot_s, points))
