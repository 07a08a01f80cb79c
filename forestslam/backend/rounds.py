"""The associate–optimise rounds: observations attached to poses, stacked per pass, associated with
gates that tighten from round to round, each round's graph solved (on a thinned chain first), the
control stems tied in the last round, and the verdict."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from ..config import Config
from ..errors import NothingToCorrectError
from ..frontend.observations import Observations
from ..geometry.pose import CorrectionField, Trajectory, inverse_transform_points
from .association import Association, PassStacks, associate, consensus_shifts, stack_passes
from .drift_time import DriftTime, estimate_drift_time, pass_pairs
from .gnss_error import MotionModel
from .graph import GraphResult, gtsam_poses, optimize
from .landmarks import LANDMARK_DIM, ControlPriors, StemConstraints
from .verdict import correction_verdict, horizontal_sigma

logger = logging.getLogger(__name__)

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: progress(stage, done, total)
Progress = Callable[[str, float, float], None]


@dataclass(frozen=True)
class RoundReport:
    gate_m: float
    kernel_m: float
    coarse: bool
    association: dict
    graph: dict


@dataclass(frozen=True)
class BackEnd:
    """What the associate–optimise rounds produced."""

    trajectory: Trajectory
    landmarks: F64
    landmark_of_observation: I64  # final round, -1 / -2 for unused / ambiguous
    motion: MotionModel
    drift_time: DriftTime
    rounds: tuple[RoundReport, ...]
    constrained_fraction: float
    verdict: dict = field(default_factory=dict)
    control: dict = field(default_factory=dict)  # the control stems' ties (empty without control)


def nearest_sample(trajectory: Trajectory, t: F64) -> I64:
    i = np.clip(np.searchsorted(trajectory.time_s, t), 1, len(trajectory) - 1)
    left = trajectory.time_s[i - 1]
    return np.where(np.abs(t - left) <= np.abs(trajectory.time_s[i] - t), i - 1, i).astype(np.int64)


@dataclass(frozen=True)
class AttachedObservations:
    """Observations held in the body frame of the trajectory sample nearest their mid-time."""

    node: I64
    centre_body_m: F64  # (m, 3)
    offsets: I64  # CSR over inlier points
    points_body_m: F64
    radius_m: F64
    t_start_s: F64
    t_end_s: F64
    stack: I64 | None = None  # (m,) pass stack of every observation (association.stack_passes)
    lean_xy: F64 | None = None  # (m, 2) its stack's lean


def attach_observations(obs: Observations, trajectory: Trajectory) -> AttachedObservations:
    """Attach each observation to its nearest pose (Kukko et al.: a stem is swept in ~0.2 s)."""
    node = nearest_sample(trajectory, obs.t_mid_s)
    xyz_n, rot_n = trajectory.xyz_m[node], trajectory.rotations[node]
    centres = np.column_stack([obs.centre_xy_m, obs.z_m])
    centre_body = inverse_transform_points(xyz_n, rot_n, centres)
    point_obs = obs.observation_of_point
    keep = obs.inlier
    pts = obs.xyz_m[keep]
    po = point_obs[keep]
    pts_body = inverse_transform_points(xyz_n[po], rot_n[po], pts) if len(pts) else np.empty((0, 3))
    counts = np.bincount(po, minlength=len(obs))
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return AttachedObservations(
        node,
        centre_body,
        offsets,
        pts_body,
        np.asarray(obs.radius_m),
        np.asarray(obs.t_start_s),
        np.asarray(obs.t_end_s),
    )


def world_centres(att: AttachedObservations, trajectory: Trajectory) -> F64:
    return trajectory.rotations[att.node].apply(att.centre_body_m) + trajectory.xyz_m[att.node]


def _constraints(
    att: AttachedObservations, landmark: I64, centres_world: F64, control: ControlPriors | None = None
) -> StemConstraints:
    use = np.flatnonzero(landmark >= 0)
    lm = landmark[use]
    k = int(lm.max()) + 1 if len(lm) else 0
    init = np.zeros((k, LANDMARK_DIM))
    z_ref = np.zeros(k)
    for j in range(k):
        members = use[lm == j]
        z_ref[j] = centres_world[members, 2].mean()
        # The lean its passes show (the bands of each pass): every band carried to the reference height.
        lean = np.median(att.lean_xy[members], axis=0) if att.lean_xy is not None else np.zeros(2)
        init[j, :2] = (centres_world[members, :2] - np.outer(centres_world[members, 2] - z_ref[j], lean)).mean(axis=0)
        init[j, 2] = np.median(att.radius_m[members])
        init[j, 3:5] = lean
    rows = [np.arange(att.offsets[o], att.offsets[o + 1]) for o in use]
    pts = att.points_body_m[np.concatenate(rows)] if rows else np.empty((0, 3))
    offsets = np.concatenate([[0], np.cumsum([len(r) for r in rows])]).astype(np.int64)
    return StemConstraints(att.node[use], lm, offsets, pts, init, z_ref, att.centre_body_m[use], control)


def _stand_nodes(chain: Trajectory, obs: Observations, landmark: I64, count: int = 12) -> I64:
    """``count`` samples of ``chain`` spread evenly in time over the stand (where associated stems were seen)."""
    t = obs.t_mid_s[landmark >= 0]
    if len(t) == 0:
        return np.empty(0, np.int64)
    return np.unique(nearest_sample(chain, np.linspace(t.min(), t.max(), count)))


def _revisited(landmark: I64, att: AttachedObservations, gap_s: float) -> bool:
    """Whether some landmark holds observations of two passes (seen more than ``gap_s`` apart): pieces of
    one pass may share a landmark, but only a revisit ties the trajectory to itself."""
    use = landmark >= 0
    if not use.any():
        return False
    k = int(landmark[use].max()) + 1
    first_end = np.full(k, np.inf)
    np.minimum.at(first_end, landmark[use], att.t_end_s[use])
    last_start = np.full(k, -np.inf)
    np.maximum.at(last_start, landmark[use], att.t_start_s[use])
    return bool(np.any(last_start - first_end > gap_s))


#: tie(current trajectory, landmarks, observations attached, landmark of each observation) ->
#: absolute ties (or None), what was done (JSON-ready), the landmark of each observation (a control
#: stem seen on one pass only becomes a landmark of its own)
ControlTie = Callable[["Trajectory", F64, "AttachedObservations", I64], "tuple[ControlPriors | None, dict, I64]"]


@dataclass(frozen=True)
class _Rounds:
    """What every round's solve shares: the full-rate chain and its observations, the thinned chain and
    its observations (None when the chain is not thinned), the control tie."""

    trajectory: Trajectory
    att: AttachedObservations
    obs: Observations
    thin_chain: Trajectory | None
    att_thin: AttachedObservations | None
    rate_hz: float
    cfg: Config
    tie: ControlTie | None


@dataclass(frozen=True)
class _Solved:
    result: GraphResult
    trajectory: Trajectory
    landmark: I64
    control: dict | None  # the tie's report, when this round tied the control stems


def _solve_round(
    ctx: _Rounds, current: Trajectory, landmark: I64, kernel: float, coarse: bool, warm: bool, last: bool
) -> _Solved:
    """One round's solve: on the thinned chain (if any), then, in the ``last`` round, on every sample.
    With control stems the last round ties them between the two: the thinned solve has made the stand
    one sharp block already, and the full-rate solve moves it into place at no extra cost."""
    cfg, trajectory, att = ctx.cfg, ctx.trajectory, ctx.att
    thinned = None
    if ctx.thin_chain is not None:
        assert ctx.att_thin is not None
        thin_now = current.thinned(ctx.rate_hz)  # the same samples as thin_chain
        thinned = optimize(
            ctx.thin_chain,
            _constraints(ctx.att_thin, landmark, world_centres(ctx.att_thin, thin_now)),
            cfg.graph,
            initial_poses=gtsam_poses(thin_now) if warm else None,
            kernel_m=kernel,
            coarse=coarse,
            placement_nodes=_stand_nodes(ctx.thin_chain, ctx.obs, landmark) if last else None,
        )
        current = CorrectionField.between(ctx.thin_chain, thinned.trajectory).apply_to_trajectory(trajectory)
        if not last:
            return _Solved(thinned, current, landmark, None)
    priors, control = None, None
    if last and ctx.tie is not None and thinned is not None:
        priors, control, landmark = ctx.tie(current, thinned.landmarks, att, landmark)
    result = optimize(
        trajectory,
        _constraints(att, landmark, world_centres(att, current), priors),
        cfg.graph,
        initial_poses=gtsam_poses(current) if warm else None,
        kernel_m=kernel,
        coarse=coarse,
        placement_nodes=_stand_nodes(trajectory, ctx.obs, landmark) if last and thinned is None else None,
    )
    current = result.trajectory
    if last and ctx.tie is not None and thinned is None:
        # No thinned chain: tie the solved stand, then solve every sample once more with the ties.
        priors, control, landmark = ctx.tie(current, result.landmarks, att, landmark)
        if priors is not None:
            result = optimize(
                trajectory,
                _constraints(att, landmark, world_centres(att, current), priors),
                cfg.graph,
                initial_poses=gtsam_poses(current),
                kernel_m=kernel,
            )
            current = result.trajectory
    if priors is not None and control is not None:
        control["landmark_residual_after_m"] = np.round(priors.residuals_m(result.landmarks), 4).tolist()
    if thinned is not None:
        result = dataclasses.replace(
            result,
            stats={
                **result.stats,
                "thinned_start": {k: thinned.stats[k] for k in ("poses", "relinearisations", "build_s", "solve_s")},
                **({"stand_placement": thinned.stats["stand_placement"]} if "stand_placement" in thinned.stats else {}),
            },
        )
    return _Solved(result, current, landmark, control)


def _no_progress(stage: str, done: int, total: int) -> None:
    """No progress display."""


def run_backend(
    obs: Observations,
    trajectory: Trajectory,
    cfg: Config,
    progress: Progress | None = None,
    tie: ControlTie | None = None,
) -> BackEnd:
    """Associate, optimise, re-associate with tighter gates, as many rounds as ``association.gates_m``.

    ``tie`` (control stems, :func:`forestslam.backend.control.control_tie`) is asked in the last round,
    once the stand is one sharp block, which landmarks to tie to surveyed positions; the round's
    full-rate solve holds them.
    """
    att, stacks = _stacked_observations(obs, trajectory, cfg)
    stack_node = nearest_sample(trajectory, 0.5 * (stacks.t_start_s + stacks.t_end_s))
    ctx = _rounds_context(obs, trajectory, att, cfg, tie)
    a_cfg = cfg.association
    control: dict = {}
    current = trajectory
    rounds: list[RoundReport] = []
    result: GraphResult | None = None
    landmark = np.full(len(obs), -1, np.int64)
    n_rounds = len(a_cfg.gates_m)
    show = progress or _no_progress
    show("optimize", 0, n_rounds)
    for r, (gate, kernel) in enumerate(zip(a_cfg.gates_m, a_cfg.kernels_m)):
        # The first round pulls passes together through circle centres; later ones fit circles.
        coarse = r == 0
        assoc = _round_association(r == 0, gate, att, current, stacks, stack_node, trajectory, cfg)
        if assoc.n_landmarks == 0 or r == 0 and not _revisited(assoc.landmark, att, cfg.observations.gap_s):
            if r == 0:
                raise NothingToCorrectError(
                    f"no stem was seen on two passes within the {gate:.2f} m gate ({len(obs)} observations, "
                    f"{assoc.counts()['ambiguous']} ambiguous): nothing constrains the trajectory, so no "
                    "corrected cloud was written"
                )
            logger.warning("round %d: no associations within %.2f m; keeping the previous round", r + 1, gate)
            break
        if r == 0:
            drift = _drift_time(assoc, att, stacks, stack_node, trajectory, cfg)
            ctx = dataclasses.replace(ctx, cfg=_with_correlation_time(cfg, drift.seconds))
        solved = _solve_round(
            ctx, current, assoc.landmark, kernel, coarse, warm=r > 0, last=r == n_rounds - 1 and not coarse
        )
        result, current, landmark = solved.result, solved.trajectory, solved.landmark
        if solved.control is not None:
            control = solved.control
        rounds.append(RoundReport(gate, kernel, coarse, assoc.counts(), result.stats))
        logger.info(
            "round %d: gate %.2f m, %s, error %.4g -> %.4g",
            r + 1,
            gate,
            assoc.counts(),
            result.stats["initial_error"],
            result.stats["final_error"],
        )
        show("optimize", r + 1, n_rounds)
    assert result is not None
    used_t = obs.t_mid_s[landmark >= 0]
    verdict = correction_verdict(
        trajectory, current, used_t, control.get("tied", 0), placement=result.stats.get("stand_placement")
    )
    return BackEnd(
        current,
        result.landmarks,
        landmark,
        result.motion,
        drift,
        tuple(rounds),
        verdict["constrained_fraction"],
        verdict,
        control,
    )


DRIFT_TIME_SEARCH_S = (3.0, 300.0)  # from a filter that reconverges in seconds to one that drifts for minutes
DRIFT_TIME_MIN_PAIRS = 30


def _drift_time(
    assoc: Association,
    att: AttachedObservations,
    stacks: PassStacks,
    stack_node: I64,
    trajectory: Trajectory,
    cfg: Config,
) -> DriftTime:
    """The GNSS-IMU error's correlation time: configured, or estimated from the first round's pass pairs
    as the input trajectory places them (:mod:`forestslam.backend.drift_time`); the estimate is
    reported either way."""
    g = cfg.graph
    tree = np.full(len(stacks), -1, np.int64)
    tree[stacks.stack] = assoc.landmark
    centres = world_centres(att, trajectory)
    xy = stacks.centres(centres[:, :2], centres[:, 2])
    sigma = horizontal_sigma(trajectory, g.default_sigma_xy_m)[stack_node]
    pairs = pass_pairs(tree, xy, 0.5 * (stacks.t_start_s + stacks.t_end_s), sigma)
    drift = estimate_drift_time(pairs, g.drift_time_fallback_s, DRIFT_TIME_SEARCH_S, DRIFT_TIME_MIN_PAIRS)
    if g.drift_time_s > 0:
        drift = dataclasses.replace(drift, seconds=g.drift_time_s, source="configured (graph.drift_time_s)")
    logger.info(
        "GNSS-IMU error correlation time %.1f s, %s; the stems' pass pairs suggest %.1f s",
        drift.seconds,
        drift.source,
        drift.estimated_s,
    )
    return drift


def _with_correlation_time(cfg: Config, seconds: float) -> Config:
    return dataclasses.replace(cfg, graph=dataclasses.replace(cfg.graph, drift_time_s=seconds))


def _stacked_observations(
    obs: Observations, trajectory: Trajectory, cfg: Config
) -> tuple[AttachedObservations, PassStacks]:
    """The observations attached to their poses, and the bands of one pass over one stem stacked (as
    the input places them: within a pass the drift barely moves), each observation with its stack's
    lean; passes are then associated stack to stack, at one height."""
    att = attach_observations(obs, trajectory)
    centres_in = world_centres(att, trajectory)
    stacks = stack_passes(
        centres_in[:, :2],
        centres_in[:, 2],
        obs.band,
        obs.bands_m.mean(axis=1),
        att.radius_m,
        att.t_start_s,
        att.t_end_s,
        cfg.association,
        same_pass_gap_s=cfg.observations.gap_s,
    )
    return dataclasses.replace(att, stack=stacks.stack, lean_xy=stacks.lean_xy[stacks.stack]), stacks


def _rounds_context(
    obs: Observations, trajectory: Trajectory, att: AttachedObservations, cfg: Config, tie: ControlTie | None
) -> _Rounds:
    """What every round's solve shares.

    The drift is smooth over seconds: every round is solved first on the trajectory thinned to
    graph.coarse_rate_hz (a twentieth of the cost) and its correction carried to every sample; the
    last round then solves every sample from there (measured: 3 full-rate steps instead of 2 + 4).
    """
    rate = cfg.graph.coarse_rate_hz
    thin_chain = trajectory.thinned(rate) if 0 < rate < trajectory.rate_hz else None
    att_thin = (
        dataclasses.replace(attach_observations(obs, thin_chain), stack=att.stack, lean_xy=att.lean_xy)
        if thin_chain is not None
        else None
    )
    return _Rounds(trajectory, att, obs, thin_chain, att_thin, rate, cfg, tie)


def _round_association(
    first: bool,
    gate: float,
    att: AttachedObservations,
    current: Trajectory,
    stacks: PassStacks,
    stack_node: I64,
    trajectory: Trajectory,
    cfg: Config,
) -> Association:
    """One round's association of the stacks at their centres as the ``current`` trajectory places
    them, within ``gate``; the ``first`` round undoes most of the drift first (consensus shifts), so
    its loose gate finds the right trees in dense stands."""
    centres = world_centres(att, current)
    xy = stacks.centres(centres[:, :2], centres[:, 2])
    if first:
        xy = xy + consensus_shifts(
            xy,
            stacks.radius_m,
            0.5 * (stacks.t_start_s + stacks.t_end_s),
            horizontal_sigma(trajectory, cfg.graph.default_sigma_xy_m)[stack_node],
            cfg.association,
        )
    by_stack = associate(xy, stacks.radius_m, stacks.t_start_s, stacks.t_end_s, gate, cfg.association)
    return Association(by_stack.landmark[stacks.stack], gate)
