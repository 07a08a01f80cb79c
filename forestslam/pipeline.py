"""The correction, end to end: read as the method.

ground → slices → stems and observations (front-end) → associate → optimise → re-associate with
tighter gates (and, given control stems, tie them in the last round) → reproject the cloud → stems in
the corrected cloud → report.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from .backend.association import (CONTROL_STATUS, UNMATCHED as UNMATCHED_OBSERVATION, Association, associate, consensus_shifts,
                          match_control_stems, stack_passes)
from .config import Config, config_to_dict
from .errors import NothingToCorrectError
from .frontend.run import FrontEnd
from .backend.graph import LANDMARK_DIM, ControlPriors, GraphResult, MotionModel, StemConstraints, gtsam_poses, optimize
from .frontend.observations import Observations
from .geometry.pose import CorrectionField, Trajectory, inverse_transform_points
from .frontend.stems import StemFits

if TYPE_CHECKING:
    from .io.stems_table import StemTable

logger = logging.getLogger(__name__)

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: progress(stage, done, total)
Progress = Callable[[str, float, float], None]

CONSTRAINED_WINDOW_S = 5.0  # a pose within this of an associated observation counts as constrained
OPEN_SKY_SIGMA_M = 0.05  # reported horizontal 1-sigma of a GNSS fix good enough to hold the stand in place
FAR_FROM_OPEN_SKY_M = 30.0  # beyond this a stand's far end hangs on its heading: 0.1° there is > 5 cm
CONTROL_MARGIN_M = 5.0  # a control stem farther outside the cloud's extent is a wrong coordinate
CONTROL_LEFT_OUT = (*CONTROL_STATUS.values(), "no landmark", "ambiguous landmark")  # why a control stem was not tied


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
    landmark_of_observation: I64     # final round, -1 / -2 for unused / ambiguous
    motion: MotionModel
    rounds: tuple[RoundReport, ...]
    constrained_fraction: float
    verdict: dict = field(default_factory=dict)
    control: dict = field(default_factory=dict)  # the control stems' ties (empty without control)


@dataclass(frozen=True)
class CorrectionResult:
    """Everything a correction produced, JSON-ready through :meth:`report`."""

    input_trajectory: Trajectory
    corrected_trajectory: Trajectory
    stems: StemFits
    frontend: FrontEnd
    backend: BackEnd
    config: Config
    timings_s: dict = field(default_factory=dict)
    outputs: dict = field(default_factory=dict)
    reprojection: dict = field(default_factory=dict)
    input_checks: dict = field(default_factory=dict)
    control: dict = field(default_factory=dict)  # ties and residuals at the control stems (empty without)

    def report(self) -> dict:
        be, fe = self.backend, self.frontend
        obs = fe.observations
        delta = self.corrected_trajectory.xyz_m - self.input_trajectory.xyz_m
        dh = np.hypot(delta[:, 0], delta[:, 1])
        dyaw = ((self.corrected_trajectory.rpy_deg[:, 2] - self.input_trajectory.rpy_deg[:, 2] + 180) % 360) - 180
        return {
            "input_checks": self.input_checks,
            "survey": {"points": fe.points, "dbh_slice_points": fe.dbh_slice_points,
                       "correction_slice_points": fe.correction_slice_points, "origin_m": fe.origin_m},
            "stems_detected": len(self.stems),
            "observations": {"total": 0 if obs is None else len(obs), **(be.rounds[-1].association if be.rounds else {}),
                             "per_band": [] if obs is None else obs.per_band(be.landmark_of_observation >= 0)},
            "rounds": [dataclasses.asdict(r) for r in be.rounds],
            "motion_model": dataclasses.asdict(be.motion),
            "constrained_fraction": round(be.constrained_fraction, 4),
            "verdict": be.verdict,
            "control": self.control or None,
            "correction": {
                "horizontal_m": {"mean": float(dh.mean()), "p95": float(np.percentile(dh, 95)), "max": float(dh.max())},
                "vertical_m": {"mean": float(np.abs(delta[:, 2]).mean()), "max": float(np.abs(delta[:, 2]).max())},
                "heading_deg": {"mean": float(np.abs(dyaw).mean()), "max": float(np.abs(dyaw).max())},
            },
            "reprojection": self.reprojection,
            "timings_s": self.timings_s,
            "outputs": self.outputs,
            "config": config_to_dict(self.config),
        }


def _nearest_sample(trajectory: Trajectory, t: F64) -> I64:
    i = np.clip(np.searchsorted(trajectory.time_s, t), 1, len(trajectory) - 1)
    left = trajectory.time_s[i - 1]
    return np.where(np.abs(t - left) <= np.abs(trajectory.time_s[i] - t), i - 1, i).astype(np.int64)


@dataclass(frozen=True)
class _Attached:
    """Observations held in the body frame of the trajectory sample nearest their mid-time."""

    node: I64
    centre_body_m: F64           # (m, 3)
    offsets: I64                 # CSR over inlier points
    points_body_m: F64
    radius_m: F64
    t_start_s: F64
    t_end_s: F64
    stack: I64 | None = None     # (m,) pass stack of every observation (association.stack_passes)
    lean_xy: F64 | None = None   # (m, 2) its stack's lean


def attach_observations(obs: Observations, trajectory: Trajectory) -> _Attached:
    """Attach each observation to its nearest pose (Kukko et al.: a stem is swept in ~0.2 s)."""
    node = _nearest_sample(trajectory, obs.t_mid_s)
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
    return _Attached(node, centre_body, offsets, pts_body, np.asarray(obs.radius_m), np.asarray(obs.t_start_s),
                     np.asarray(obs.t_end_s))


def _sigma_xy(trajectory: Trajectory, default_m: float) -> F64:
    """(n,) horizontal 1-σ per sample: the trajectory's own, else the configured default."""
    if trajectory.sigma_xyz_m is None:
        return np.full(len(trajectory), default_m)
    return np.hypot(*trajectory.sigma_xyz_m[:, :2].T) / np.sqrt(2)


def _world_centres(att: _Attached, trajectory: Trajectory) -> F64:
    return trajectory.rotations[att.node].apply(att.centre_body_m) + trajectory.xyz_m[att.node]


def _constraints(att: _Attached, landmark: I64, centres_world: F64,
                 control: ControlPriors | None = None) -> StemConstraints:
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


def _constrained_mask(trajectory: Trajectory, times_s: F64) -> NDArray[np.bool_]:
    """Samples within CONSTRAINED_WINDOW_S of an associated observation."""
    if len(times_s) == 0:
        return np.zeros(len(trajectory), bool)
    t = np.sort(times_s)
    i = np.clip(np.searchsorted(t, trajectory.time_s), 1, len(t) - 1)
    nearest = np.minimum(np.abs(trajectory.time_s - t[i - 1]), np.abs(trajectory.time_s - t[i]))
    return nearest <= CONSTRAINED_WINDOW_S


def _stretches(mask: NDArray[np.bool_], time_s: F64, min_s: float) -> list[list[float]]:
    """[start, end] (s from the first sample) of the runs of ``mask`` lasting at least ``min_s``."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    out = []
    for a, b in zip(edges[::2], edges[1::2]):
        if time_s[b - 1] - time_s[a] >= min_s:
            out.append([round(float(time_s[a] - time_s[0]), 1), round(float(time_s[b - 1] - time_s[0]), 1)])
    return out


def _stand_nodes(chain: Trajectory, obs: Observations, landmark: I64, count: int = 12) -> I64:
    """``count`` samples of ``chain`` spread evenly in time over the stand (where associated stems were seen)."""
    t = obs.t_mid_s[landmark >= 0]
    if len(t) == 0:
        return np.empty(0, np.int64)
    return np.unique(_nearest_sample(chain, np.linspace(t.min(), t.max(), count)))


def _revisited(landmark: I64, att: _Attached, gap_s: float) -> bool:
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


def correction_verdict(source: Trajectory, target: Trajectory, used_times_s: F64, control_ties: int = 0,
                       placement: dict | None = None) -> dict:
    """What was and was not constrained, and whether the correction stays within what the input's
    own 1-σ allows; plain-words ``summary`` lines for the report and the command line.

    A correction beyond 3× the reported 1-σ is not impossible (a reported σ can be optimistic), but it
    is where a wrong association would show: those stretches are listed for a look.
    """
    constrained = _constrained_mask(source, used_times_s)
    free = _stretches(~constrained, source.time_s, 10.0)
    dh = np.hypot(*(target.xyz_m - source.xyz_m)[:, :2].T)
    out: dict = {"constrained_fraction": round(float(constrained.mean()), 4), "unconstrained_stretches_s": free}
    lines = [f"{100 * constrained.mean():.0f} % of the survey lies within {CONSTRAINED_WINDOW_S:.0f} s of a stem "
             f"seen on two passes; elsewhere the trajectory keeps its input shape, bent only smoothly"]
    if free:
        lines.append(f"{len(free)} stretch(es) of 10 s or more without such stems, e.g. {free[0][0]}-{free[0][1]} s")
    if source.sigma_xyz_m is not None:
        sig = np.maximum(_sigma_xy(source, 0.0), 1e-3)
        ratio = dh / sig
        beyond = _stretches(ratio > 3.0, source.time_s, 0.5)
        out.update(correction_over_sigma={"p95": round(float(np.percentile(ratio, 95)), 2),
                                          "max": round(float(ratio.max()), 2)},
                   beyond_3_sigma_stretches_s=beyond)
        if beyond:
            lines.append(f"the correction exceeds 3x the trajectory's reported 1-sigma in {len(beyond)} stretch(es), "
                         f"e.g. {beyond[0][0]}-{beyond[0][1]} s: check the stems there")
        else:
            lines.append(f"the correction stays within 3x the trajectory's reported 1-sigma (p95 {np.percentile(ratio, 95):.1f}x)")
        absolute = _absolute_reference(source.time_s, target.xyz_m[:, :2], sig, used_times_s)
        if control_ties:
            # Surveyed stems hold the block now, not only the GNSS around it.
            absolute.update(control_stems_tied=control_ties, summary=(
                f"absolute position: held by {control_ties} control stem(s) tied to the stand, with "
                f"{absolute['open_sky_before_s']:.0f} s of open-sky GNSS before the stems and "
                f"{absolute['open_sky_after_s']:.0f} s after"))
            if control_ties >= 2:  # two tied stems hold the block's heading as well
                absolute.pop("orientation", None)
        if placement is not None:
            # What the survey knows of the block's place: the posterior of its common shift and turn.
            sx, sy = placement["shift_sigma_m"]
            absolute.update(stand_shift_sigma_m=[sx, sy], stand_turn_sigma_deg=placement["turn_sigma_deg"],
                            placement=(f"the stand's common shift has a posterior 1-sigma of {100 * sx:.1f} cm (x) "
                                       f"and {100 * sy:.1f} cm (y), its turn {placement['turn_sigma_deg']:.3f} deg "
                                       "(the graph's marginal covariance): its absolute place is known no better"))
        out["absolute_reference"] = absolute
        lines.append(absolute["summary"])
        if "placement" in absolute:
            lines.append(absolute["placement"])
        if "orientation" in absolute:
            lines.append(absolute["orientation"])
    out["summary"] = lines
    return out


def _absolute_reference(time_s: F64, xy_m: F64, sigma_h_m: F64, used_times_s: F64) -> dict:
    """Where the stand's absolute position comes from. Stems tie the passes to each other, not to the
    map: the block they form sits where the GNSS puts it, held mostly by the open-sky stretches on
    either side. Measured on the simulator (bench_correct), the corrected stand's common offset is about
    the open-sky GNSS's own error, so that is the honest expectation to state. Its orientation is held
    the same way: where all open sky lies at one end, the far end's position rests on the heading (a
    dense scene measured with open sky at the west end only: the block turned 0.15°, 20 cm 80 m away)."""
    open_sky = sigma_h_m <= OPEN_SKY_SIGMA_M
    dt = np.diff(time_s, append=time_s[-1])
    t0, t1 = (float(used_times_s.min()), float(used_times_s.max())) if len(used_times_s) else (np.inf, -np.inf)
    before = float(dt[open_sky & (time_s < t0)].sum())
    after = float(dt[open_sky & (time_s > t1)].sum())
    stand = (time_s >= t0) & (time_s <= t1)
    canopy_sigma = float(np.median(sigma_h_m[stand])) if stand.any() else float(np.median(sigma_h_m))
    out = {"open_sky_sigma_m": OPEN_SKY_SIGMA_M, "open_sky_before_s": round(before, 1),
           "open_sky_after_s": round(after, 1), "median_sigma_among_stems_m": round(canopy_sigma, 3)}
    if before + after > 0:
        best = float(np.median(sigma_h_m[open_sky]))
        out["summary"] = (f"absolute position: held by {before:.0f} s of open-sky GNSS before the stems and {after:.0f} s "
                          f"after (reported 1-sigma <= {100 * OPEN_SKY_SIGMA_M:.0f} cm, median {100 * best:.1f} cm); "
                          "stems fix the passes to each other, so the stand's absolute error is about that GNSS's")
        if stand.any():
            from scipy.spatial import cKDTree

            reach = float(cKDTree(xy_m[open_sky]).query(xy_m[stand])[0].max())
            per_tenth_deg = reach * np.radians(0.1)
            out.update(stand_reach_from_open_sky_m=round(reach, 1),
                       far_end_move_per_0_1_deg_heading_m=round(per_tenth_deg, 3))
            if reach > FAR_FROM_OPEN_SKY_M:
                out["orientation"] = (f"orientation: the stand reaches {reach:.0f} m from the nearest open-sky fix, "
                                      f"where its position rests on the heading (0.1 deg = {100 * per_tenth_deg:.0f} cm "
                                      "there): leave the stand into the open on its far side to hold both ends")
    else:
        out["summary"] = (f"absolute position: no open-sky GNSS (reported 1-sigma <= {100 * OPEN_SKY_SIGMA_M:.0f} cm) "
                          f"before or after the stems: the stand rests on GNSS under canopy (median 1-sigma "
                          f"{canopy_sigma:.2f} m), so expect an absolute offset of that order; start and end the "
                          "survey in the open")
    return out


#: tie(current trajectory, landmarks, observations attached, landmark of each observation) ->
#: absolute ties (or None), what was done (JSON-ready), the landmark of each observation (a control
#: stem seen on one pass only becomes a landmark of its own)
ControlTie = Callable[["Trajectory", F64, "_Attached", I64], "tuple[ControlPriors | None, dict, I64]"]


def run_backend(obs: Observations, trajectory: Trajectory, cfg: Config,
                progress: Progress | None = None, tie: ControlTie | None = None) -> BackEnd:
    """Associate, optimise, re-associate with tighter gates, as many rounds as ``association.gates_m``.

    ``tie`` (control stems, :func:`control_tie`) is asked in the last round, once the stand is one
    sharp block, which landmarks to tie to surveyed positions; the round's full-rate solve holds them.
    """
    att = attach_observations(obs, trajectory)
    a_cfg = cfg.association
    # The bands of one pass over one stem are stacked first (as the input places them: within a pass
    # the drift barely moves); passes are then associated stack to stack, at one height.
    centres_in = _world_centres(att, trajectory)
    stacks = stack_passes(centres_in[:, :2], centres_in[:, 2], obs.band, obs.bands_m.mean(axis=1), att.radius_m,
                          att.t_start_s, att.t_end_s, a_cfg, same_pass_gap_s=cfg.observations.gap_s)
    att = dataclasses.replace(att, stack=stacks.stack, lean_xy=stacks.lean_xy[stacks.stack])
    stack_node = _nearest_sample(trajectory, 0.5 * (stacks.t_start_s + stacks.t_end_s))
    # The drift is smooth over seconds: every round is solved first on the trajectory thinned to
    # graph.coarse_rate_hz (a twentieth of the cost) and its correction carried to every sample; the
    # last round then solves every sample from there (measured: 3 full-rate steps instead of 2 + 4).
    rate = cfg.graph.coarse_rate_hz
    thin_chain = trajectory.thinned(rate) if 0 < rate < trajectory.rate_hz else None
    att_thin = (dataclasses.replace(attach_observations(obs, thin_chain), stack=att.stack, lean_xy=att.lean_xy)
                if thin_chain is not None else None)

    control: dict = {}

    def solve(current: Trajectory, landmark: I64, kernel: float, coarse: bool, warm: bool, last: bool
              ) -> tuple[GraphResult, Trajectory, I64]:
        """One round's solve: on the thinned chain (if any), then, in the ``last`` round, on every sample.
        With control stems the last round ties them between the two: the thinned solve has made the
        stand one sharp block already, and the full-rate solve moves it into place at no extra cost."""
        nonlocal control
        thinned_stats = None
        result = None
        priors = None
        if thin_chain is not None:
            thin_now = current.thinned(rate)  # the same samples as thin_chain
            result, _ = optimize(thin_chain, _constraints(att_thin, landmark, _world_centres(att_thin, thin_now)),
                                 cfg.graph, initial_poses=gtsam_poses(thin_now) if warm else None,
                                 kernel_m=kernel, coarse=coarse,
                                 placement_nodes=_stand_nodes(thin_chain, obs, landmark) if last else None)
            current = CorrectionField.between(thin_chain, result.trajectory).apply_to_trajectory(trajectory)
            thinned_stats = result.stats
        if thin_chain is None or last:
            if last and tie is not None and result is not None:
                priors, control, landmark = tie(current, result.landmarks, att, landmark)
            result, _ = optimize(trajectory, _constraints(att, landmark, _world_centres(att, current), priors),
                                 cfg.graph, initial_poses=gtsam_poses(current) if warm else None, kernel_m=kernel,
                                 coarse=coarse,
                                 placement_nodes=_stand_nodes(trajectory, obs, landmark) if last and thin_chain is None
                                 else None)
            current = result.trajectory
            if last and tie is not None and thin_chain is None:
                # No thinned chain: tie the solved stand, then solve every sample once more with the ties.
                priors, control, landmark = tie(current, result.landmarks, att, landmark)
                if priors is not None:
                    result, _ = optimize(trajectory, _constraints(att, landmark, _world_centres(att, current), priors),
                                         cfg.graph, initial_poses=gtsam_poses(current), kernel_m=kernel)
                    current = result.trajectory
            if priors is not None:
                control["landmark_residual_after_m"] = np.round(priors.residuals_m(result.landmarks), 4).tolist()
            if thinned_stats is not None:
                result = dataclasses.replace(result, stats={**result.stats, "thinned_start": {
                    k: thinned_stats[k] for k in ("poses", "relinearisations", "build_s", "solve_s")},
                    **({"stand_placement": thinned_stats["stand_placement"]} if "stand_placement" in thinned_stats
                       else {})})
        return result, current, landmark

    current = trajectory
    rounds: list[RoundReport] = []
    result: GraphResult | None = None
    landmark = np.full(len(obs), -1, np.int64)
    n_rounds = len(a_cfg.gates_m)
    for r, (gate, kernel) in enumerate(zip(a_cfg.gates_m, a_cfg.kernels_m)):
        # The first round pulls passes together through circle centres; later ones fit circles.
        coarse = r == 0
        centres = _world_centres(att, current)
        xy = stacks.centres(centres[:, :2], centres[:, 2])
        if r == 0:
            # Undo most of the drift first, so the loose first gate finds the right trees in dense stands.
            xy = xy + consensus_shifts(xy, stacks.radius_m, 0.5 * (stacks.t_start_s + stacks.t_end_s),
                                       _sigma_xy(trajectory, cfg.graph.default_sigma_xy_m)[stack_node], a_cfg)
        by_stack = associate(xy, stacks.radius_m, stacks.t_start_s, stacks.t_end_s, gate, a_cfg)
        assoc = Association(by_stack.landmark[stacks.stack], gate)
        if assoc.n_landmarks == 0 or r == 0 and not _revisited(assoc.landmark, att, cfg.observations.gap_s):
            if r == 0:
                raise NothingToCorrectError(
                    f"no stem was seen on two passes within the {gate:.2f} m gate ({len(obs)} observations, "
                    f"{assoc.counts()['ambiguous']} ambiguous): nothing constrains the trajectory, so no "
                    "corrected cloud was written")
            logger.warning("round %d: no associations within %.2f m; keeping the previous round", r + 1, gate)
            break
        result, current, landmark = solve(current, assoc.landmark, kernel, coarse, warm=r > 0,
                                          last=r == n_rounds - 1 and not coarse)
        rounds.append(RoundReport(gate, kernel, coarse, assoc.counts(), result.stats))
        logger.info("round %d: gate %.2f m, %s, error %.4g -> %.4g", r + 1, gate, assoc.counts(),
                    result.stats["initial_error"], result.stats["final_error"])
        if progress is not None:
            progress("optimize", r + 1, n_rounds)
    assert result is not None
    used_t = obs.t_mid_s[landmark >= 0]
    verdict = correction_verdict(trajectory, current, used_t, control.get("tied", 0),
                                 placement=result.stats.get("stand_placement"))
    return BackEnd(current, result.landmarks, landmark, result.motion, tuple(rounds),
                   verdict["constrained_fraction"], verdict, control)


def control_tie(fe: FrontEnd, trajectory: Trajectory, control: "StemTable", sigma: F64, cfg: Config) -> ControlTie:
    """The ``tie`` of :func:`run_backend` for surveyed control stems (``control`` around ``fe.origin_m``,
    ``sigma`` their horizontal 1-σ, from :func:`read_control_stems`).

    The stems are refitted at 1.3 m in the cloud as the current correction moves it, matched to the
    control stems (:func:`forestslam.backend.association.match_control_stems`), and each matched tree's landmark
    (its circle 3-3.5 m up) is tied to the surveyed position carried up the tree's own lean: the
    landmark's centre minus the refitted 1.3 m centre, both in the corrected cloud, where the block's
    offset cancels.
    """
    # Stems are refitted only this far around the control stems: whatever a control stem can match.
    reach = cfg.control.search_m + cfg.stems.max_diameter_m

    def tie(current: Trajectory, landmarks: F64, att: _Attached, landmark: I64
            ) -> tuple[ControlPriors | None, dict, I64]:
        stems = _stems_near(fe, CorrectionField.between(trajectory, current), control.xy_m, reach, cfg)
        match = match_control_stems(control.xy_m, control.dbh_m, stems.xy_m, np.asarray(stems.dbh_m), cfg.control)
        status = {str(control.id[i]): CONTROL_STATUS[int(c)] for i, c in enumerate(match.stem) if c < 0}
        report = {"control_stems": len(control), "offset_before_m": None if not np.all(np.isfinite(match.offset_m))
                  else np.round(match.offset_m, 4).tolist(), "support": match.support}
        tied = np.flatnonzero(match.stem >= 0)
        stem_xy = stems.xy_m[match.stem[tied]]
        # Each tied tree's landmark (its circle 3-3.5 m up): the nearest to its 1.3 m centre within the
        # last association gate, clearly nearer than any other; a tree seen on one pass only has none,
        # and its one unassociated observation there becomes one.
        gate, ratio = cfg.association.gates_m[-1], cfg.association.ambiguity_ratio
        centres = _world_centres(att, current)[:, :2]
        landmark = landmark.copy()
        targets, lm_of, rows = [], [], []
        for i, xy, dbh in zip(tied, stem_xy, control.dbh_m[tied]):
            d = np.hypot(*(landmarks[:, :2] - xy).T) if len(landmarks) else np.empty(0)
            near = np.argsort(d)[:2]
            near = near[d[near] <= gate]
            if len(near) == 2 and d[near[1]] < ratio * max(d[near[0]], cfg.association.min_separation_m):
                status[str(control.id[i])] = "ambiguous landmark"
                continue
            if len(near):
                j = int(near[0])
                lean = landmarks[j, :2] - xy
            else:
                alone = np.flatnonzero((landmark == UNMATCHED_OBSERVATION) & (np.hypot(*(centres - xy).T) <= gate)
                                       & (np.abs(att.radius_m - dbh / 2) <= np.maximum(
                                           cfg.association.radius_tolerance_m,
                                           cfg.association.radius_tolerance_fraction * att.radius_m)))
                # One pass's observations: its bands (one stack), not two stems'.
                lone = len(alone) > 0 and (att.stack is None and len(alone) == 1
                                           or att.stack is not None and len(np.unique(att.stack[alone])) == 1)
                if not lone:
                    status[str(control.id[i])] = "no landmark" if len(alone) == 0 else "ambiguous landmark"
                    continue
                j = int(landmark.max()) + 1
                landmark[alone] = j
                lean = centres[alone].mean(axis=0) - xy
            if j in lm_of:  # two control stems on one landmark: neither is trusted
                status[str(control.id[i])] = status[str(control.id[rows[lm_of.index(j)]])] = "ambiguous landmark"
                continue
            status[str(control.id[i])] = "tied"
            targets.append(control.xy_m[i] + lean)
            lm_of.append(j)
            rows.append(i)
        keep = [k for k, i in enumerate(rows) if status[str(control.id[i])] == "tied"]
        report.update(tied=len(keep), status=status)
        report.update({name: sum(1 for v in status.values() if v == name) for name in CONTROL_LEFT_OUT})
        if len(keep) < min(cfg.control.min_ties, len(control)):
            # One tie cannot be checked against another: a blunder in it would move the whole stand.
            for k in keep:
                status[str(control.id[rows[k]])] = "too few ties"
            report.update(tied=0, ties_found=len(keep))
            logger.warning("control stems: %d tie(s) found, fewer than control.min_ties = %d; the GNSS alone "
                           "holds the stand", len(keep), cfg.control.min_ties)
            return None, report, landmark
        rows_kept = np.asarray(rows)[keep]
        priors = ControlPriors(np.asarray(lm_of, np.int64)[keep], np.asarray(targets)[keep], sigma[rows_kept],
                               cfg.control.huber_k)
        return priors, report, landmark

    return tie


def control_residuals(control: "StemTable", stems: StemFits, match_m: float) -> dict:
    """Control stem minus the nearest corrected stem at 1.3 m (within ``match_m``): the check a
    surveyor reads. The tied stems were fitted to these positions, so their residuals are optimistic;
    stems left out of the ties are an independent check."""
    if len(control) == 0 or len(stems) == 0:
        return {"matched": 0}
    dist, k = cKDTree(stems.xy_m).query(control.xy_m, distance_upper_bound=match_m)
    ok = np.isfinite(dist)
    d = control.xy_m[ok] - stems.xy_m[k[ok]]
    out: dict = {"matched": int(ok.sum())}
    if ok.any():
        err = np.hypot(*d.T)
        out.update(mean_m=round(float(err.mean()), 4), rms_m=round(float(np.sqrt(np.mean(err ** 2))), 4),
                   max_m=round(float(err.max()), 4), mean_offset_m=np.round(d.mean(axis=0), 4).tolist(),
                   by_stem={str(i): round(float(e), 4) for i, e in zip(control.id[ok], err)})
    return out


def correct(survey_path: str | Path, trajectory_path: str | Path, out_dir: str | Path | None = None,
            config: Config | None = None, progress: Progress | None = None,
            control_path: str | Path | None = None) -> CorrectionResult:
    """Correct a survey's trajectory with its stems and write the corrected cloud and tables.

    Parameters
    ----------
    survey_path : LAS/LAZ cloud georeferenced with ``trajectory_path``.
    trajectory_path : trajectory CSV or TUM file (the GNSS-IMU solution).
    out_dir : existing folder for ``corrected.laz``, ``trajectory_corrected.csv``, ``stems.csv``,
        ``report.json`` and ``config.toml``; None computes without writing.
    config : configuration; defaults when None.
    progress : optional ``progress(stage, done, total)``.
    control_path : optional control stems, surveyed independently (CSV ``id,x,y,dbh[,z][,sigma_xy]``,
        world metres at 1.3 m, same CRS as the cloud): where they can be tied to stems of the corrected
        cloud one to one, they hold the stand's absolute position instead of the GNSS alone.
    """
    from .frontend.run import run_frontend
    from .io.timebase import check_time_overlap
    from .validation import validate_inputs

    cfg = config if config is not None else Config()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    # 0. Inputs, checked before the long stages.
    checked = validate_inputs(survey_path, trajectory_path, cfg)
    info, trajectory = checked.info, checked.trajectory
    if out_dir is not None:
        # The corrected cloud is about the input's size: find a full disk now, not after the long stages.
        from .io.atomic import check_output_folder

        needed = int(1.05 * info.path.stat().st_size + 2 * Path(trajectory_path).stat().st_size) + (10 << 20)
        check_output_folder(out_dir, needed_bytes=needed)
    control, control_sigma = (read_control_stems(control_path, trajectory.origin_m, info, cfg.control.sigma_m)
                              if control_path is not None else (None, None))
    timings["validate"] = time.perf_counter() - t0
    # 1-3. Front-end: DTM, slices, stems, one observation per pass over each stem.
    fe = run_frontend(survey_path, cfg, trajectory=trajectory,
                      progress=(lambda s, d, n: progress(s, d, n)) if progress else None)
    timings["frontend"] = time.perf_counter() - t0
    obs = fe.observations
    if obs is None or len(obs) == 0:
        raise NothingToCorrectError(f"no stem observations were found in {info.path.name}: nothing to correct")
    check_time_overlap((float(obs.t_start_s.min()), float(obs.t_end_s.max())), trajectory.span_s,
                       cloud_time_type=info.gps_time_type, cloud_name=info.path.name,
                       trajectory_name=Path(trajectory_path).name)
    # 4-5. Back-end: associate, optimise, re-associate.
    t1 = time.perf_counter()
    be = run_backend(obs, trajectory, cfg, progress,
                     tie=control_tie(fe, trajectory, control, control_sigma, cfg) if control is not None else None)
    timings["backend"] = time.perf_counter() - t1
    corrected = be.trajectory
    checks = checked.to_dict()
    if out_dir is None:
        # 6. Stems in the corrected cloud: the DBH slice moved with the correction, fitted again.
        stems, timings["stems_corrected"] = _timed(_stems_after, fe, trajectory, corrected, cfg)
        timings["total"] = time.perf_counter() - t0
        return CorrectionResult(trajectory, corrected, stems, fe, be, cfg, timings, input_checks=checks,
                                control=_control_report(be, control, control_sigma, control_path, stems, cfg))
    # 6-7. The cloud streamed through p' = T'(t)·T(t)⁻¹·p while the stems are refitted beside it, then
    #      the tables and the report.
    from .outputs import write_corrected_cloud, write_correction_outputs

    t3 = time.perf_counter()
    with _beside(_refit_and_measure, fe, trajectory, corrected, cfg) as refit:
        reprojection = write_corrected_cloud(survey_path, Path(out_dir), trajectory, corrected, cfg.io.chunk_points,
                                             progress, fe.points)
        (stems, double_stems), timings["stems_corrected"] = refit()
    result = CorrectionResult(trajectory, corrected, stems, fe, be, cfg, timings, reprojection=reprojection,
                              input_checks=checks, control=_control_report(be, control, control_sigma, control_path, stems, cfg))
    result = write_correction_outputs(result, survey_path, trajectory_path, Path(out_dir), double_stems)
    timings["write"] = time.perf_counter() - t3
    timings["total"] = time.perf_counter() - t0
    return result


def read_control_stems(path: str | Path, origin_m: F64, info, default_sigma_m: float) -> "tuple[StemTable, F64]":
    """Read control stems around ``origin_m`` and check them before the long stages: every row (as a
    reference table, plus a numeric positive ``sigma_xy`` where given) and every stem within
    CONTROL_MARGIN_M of the cloud's extent (farther is a wrong coordinate or CRS).

    Returns the table and each stem's horizontal 1-σ (its ``sigma_xy``, else ``default_sigma_m``)."""
    from .io.stems_table import check_stems_in_extent, read_reference_stems, stem_sigmas

    table = read_reference_stems(path, origin_m=origin_m)
    check_stems_in_extent(table, path, info.mins[:2], info.maxs[:2], margin_m=CONTROL_MARGIN_M,
                          what=f"the extent of {info.path.name}")
    return table, stem_sigmas(table, path, default_sigma_m)


def _control_report(be: BackEnd, control: "StemTable | None", sigma: F64 | None, path, stems: StemFits,
                    cfg: Config) -> dict:
    """The control stems' part of report.json, with a plain-words ``summary`` line."""
    if control is None:
        return {}
    residual = control_residuals(control, stems, cfg.control.match_m)
    # A tied stem far off after the fit disagrees with the others: a blunder in its survey or its tree.
    sigma_of = dict(zip((str(i) for i in control.id), sigma))
    suspect = sorted(k for k, e in residual.get("by_stem", {}).items()
                     if (be.control.get("status") or {}).get(k) == "tied" and e > 3 * sigma_of[k])
    residual["beyond_3_sigma"] = suspect
    out = {"file": str(path), **be.control, "residual_at_1_3m_after": residual}
    n, tied = len(control), out.get("tied", 0)
    why = ", ".join(f"{k} {out[k]}" for k in CONTROL_LEFT_OUT if out.get(k))
    if tied:
        off = out.get("offset_before_m")
        res = out["residual_at_1_3m_after"]
        out["summary"] = (f"control stems: {tied} of {n} tied" + (f" ({why} left out)" if why else "")
                          + (f"; before the tie the stand lay {100 * np.hypot(*off):.1f} cm off them" if off else "")
                          + (f"; now the corrected stems lie {100 * res['mean_m']:.1f} cm (mean) from them at 1.3 m"
                             if res.get("matched") else "")
                          + (f"; {', '.join(suspect)} still more than 3 sigma off: check {'its' if len(suspect) == 1 else 'their'} survey"
                             if suspect else ""))
    elif out.get("ties_found"):
        out["summary"] = (f"control stems: only {out['ties_found']} of {n} could be tied ({why}), fewer than "
                          f"control.min_ties = {cfg.control.min_ties}: none applied, the GNSS alone holds the stand")
    else:
        out["summary"] = (f"control stems: none of {n} tied ({why or 'no stems'}): the GNSS alone holds the stand; "
                          "check their coordinates (the cloud's CRS, at 1.3 m) and DBH")
    return out


def _timed(fn: Callable, *args):
    """(fn(*args), seconds it took)."""
    start = time.perf_counter()
    value = fn(*args)
    return value, time.perf_counter() - start


@contextmanager
def _beside(fn: Callable, *args):
    """Run ``fn(*args)`` in a forked process while the caller goes on; yields a call that waits for it and
    returns (value, seconds). lazrs holds the GIL while it (de)compresses, so a thread could not run beside
    a LAZ rewrite (30 M points: refit + rewrite 19.9 s in turn, 17.1 s side by side). Where fork is not
    available, or this process may not have children (a Dask worker is a daemon), the call simply runs
    ``fn`` then. The process is killed if the caller fails first."""
    import multiprocessing as mp

    if "fork" not in mp.get_all_start_methods() or mp.current_process().daemon:
        yield lambda: _timed(fn, *args)
        return
    ctx = mp.get_context("fork")
    receive, send = ctx.Pipe(duplex=False)

    def child() -> None:
        logging.disable(logging.CRITICAL)  # a handler's lock may have been held by another thread at fork
        try:
            send.send(("ok", _timed(fn, *args)))
        except BaseException as exc:  # noqa: BLE001 - handed to the parent as it is
            send.send(("error", exc))

    process = ctx.Process(target=child, daemon=True)
    process.start()
    send.close()

    def wait():
        try:
            kind, payload = receive.recv()
        except EOFError:
            raise RuntimeError(f"the stem refit process ended without a result (exit code {process.exitcode})") from None
        process.join()
        if kind == "error":
            raise payload
        return payload

    try:
        yield wait
    finally:
        receive.close()
        if process.is_alive():
            process.kill()
            process.join()


def _stems_after(fe: FrontEnd, source: Trajectory, target: Trajectory, cfg: Config) -> StemFits:
    """Refit the stems on the DBH slice reprojected with the corrected trajectory."""
    field = CorrectionField.between(source, target)
    return _refit(fe, _moved_dbh_slice(fe, field), cfg, field)


def _refit_and_measure(fe: FrontEnd, source: Trajectory, target: Trajectory, cfg: Config):
    """The refitted stems and the double stems measured on them (report data), from one moved slice."""
    from .frontend.passes import report_data

    field = CorrectionField.between(source, target)
    moved = _moved_dbh_slice(fe, field)
    stems = _refit(fe, moved, cfg, field)
    before, after, times = ((fe.dbh_slice.xyz_m, moved.xyz_m, moved.gps_time_s) if moved is not None
                            else (np.empty((0, 3)), np.empty((0, 3)), np.empty(0)))
    return stems, report_data(before, after, times, source.span_s[0], stems, fe.stems, gap_s=cfg.observations.gap_s)


def _moved_dbh_slice(fe: FrontEnd, field: CorrectionField):
    """The front-end's DBH slice as the corrected cloud has it (points outside the span stay), or None
    when there is no slice with times."""
    from .frontend.ground import SlicePoints

    sl = fe.dbh_slice
    if sl is None or len(sl) == 0 or sl.gps_time_s is None:
        return None
    xyz = field.apply(sl.xyz_m, sl.gps_time_s)
    return SlicePoints(xyz, sl.gps_time_s, fe.ground.height_above_ground(xyz), sl.index)


def _stems_near(fe: FrontEnd, field: CorrectionField, xy_m: F64, reach_m: float, cfg: Config) -> StemFits:
    """The stems of the DBH slice as ``field`` moves it, refitted only within ``reach_m`` (a square)
    of the points ``xy_m``: a few control stems need a few hundredths of the slice."""
    moved = _moved_dbh_slice(fe, field)
    if moved is None:
        return fe.stems
    dist, _ = cKDTree(xy_m).query(moved.xyz_m[:, :2], distance_upper_bound=reach_m, p=np.inf)
    near = np.isfinite(dist)
    from .frontend.stems import fit_stems

    mask = fe.dbh_surface_mask[near] if fe.dbh_surface_mask is not None else None
    return fit_stems(moved.subset(near), fe.ground, cfg.stems, cfg.slices, origin_m=fe.origin_m, surface_mask=mask)


def _refit(fe: FrontEnd, moved, cfg: Config, field: CorrectionField | None = None) -> StemFits:
    from .frontend.ground import SlicePoints
    from .frontend.stems import fit_stems

    if moved is None:
        return fe.stems
    column = None
    if fe.column is not None and field is not None and fe.column.gps_time_s is not None:
        xyz = field.apply(fe.column.xyz_m, fe.column.gps_time_s)
        column = SlicePoints(xyz, fe.column.gps_time_s, fe.ground.height_above_ground(xyz), fe.column.index)
    return fit_stems(moved, fe.ground, cfg.stems, cfg.slices, origin_m=fe.origin_m, surface_mask=fe.dbh_surface_mask,
                     column=column, column_surface_mask=fe.column_surface_mask if column is not None else None)
