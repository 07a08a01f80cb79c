"""The pose graph (GTSAM): a 200 Hz chain of poses, a smooth GNSS-IMU error, stems that must look circular.

Built as numbered steps, as the GTSAM examples do:

1. one ``Pose3`` node per trajectory sample, initialised with the input trajectory;
2. motion factors between consecutive poses (:mod:`.gnss_error`): the input's relative motion, with a random-walk noise
   whose density comes from the data (the trajectory's own 1-σ columns over the drift time scale);
3. where the trajectory really is: the GNSS-IMU error as a smooth second-order Gauss–Markov process
   scaled by the reported 1-σ (knot states, linear, Huber-robust transitions against jumps), or
   independent absolute anchors at a low rate, weak and robust;
4. one landmark per associated stem (:mod:`.landmarks`): circle centre and radius at a reference height, lean and taper
   (cx, cy, r, lean_x, lean_y, taper), so that every band of the stem column agrees;
5. circularity terms: every point of an observation, held in the body frame of its pose, must lie on
   the landmark's circle seen from above; per-point Huber weights, a Cauchy kernel per observation so
   one wrong association cannot bend the trajectory. They are linearised in numpy at the current
   estimate and re-solved until nothing moves (:func:`optimize`): no Python runs inside GTSAM;
6. where stems were surveyed (control stems), their landmarks held at the surveyed positions
   (:class:`ControlPriors`, Huber-robust, reweighted in the same loop).

GTSAM's CamelCase stays in the graph modules (this one, :mod:`.gnss_error`, :mod:`.landmarks`).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..config import GraphConfig
from ..errors import OptimizationError
from ..geometry.pose import Trajectory
from .gnss_error import (
    ErrorTransitions,
    MotionModel,
    add_independent_anchors,
    add_smooth_error_prior,
    edge_densities,
    error_knots,
    motion_model,
)
from .landmarks import (
    LANDMARK_DIM,
    StemConstraints,
    StemTerms,
    linearize_stem_terms,
    stem_factors,
    stem_heights,
)

logger = logging.getLogger(__name__)

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

COARSE_CONVERGENCE_FACTOR = 20.0  # coarse round: converged at 20 × graph.convergence_m (1 cm by default)


@dataclass(frozen=True)
class GraphResult:
    """The optimised trajectory and landmarks, with the optimizer's statistics."""

    trajectory: Trajectory
    landmarks: F64  # (k, 6)
    motion: MotionModel
    stats: dict = field(default_factory=dict)


def gtsam_poses(trajectory: Trajectory) -> list:
    """One gtsam.Pose3 per sample: a warm start for :func:`optimize`."""
    import gtsam

    return _poses_from_trajectory(gtsam, trajectory)


def _poses_from_trajectory(gtsam, trajectory: Trajectory):
    R = trajectory.rotations.as_matrix()
    return [gtsam.Pose3(gtsam.Rot3(R[i]), trajectory.xyz_m[i]) for i in range(len(trajectory))]


def build_graph(
    trajectory: Trajectory,
    constraints: StemConstraints,
    cfg: GraphConfig,
    initial_poses=None,
    initial_landmarks: F64 | None = None,
):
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
        transitions = add_smooth_error_prior(gtsam, graph, values, trajectory, input_poses, start, knots, cfg)
    else:
        add_independent_anchors(gtsam, graph, trajectory, input_poses, shared_dt, cfg)
        transitions = None
    # 4. Landmarks. Priors: the radius near the observations' own arc fits (two opposite arcs offset
    #    along the line of sight fit a bigger circle just as well), the lean the passes show, and a
    #    taper of a few millimetres per metre at most.
    lms = constraints.landmark_init if initial_landmarks is None else initial_landmarks
    lean_prior = gtsam.noiseModel.Diagonal.Sigmas(
        np.array(
            [1e3, 1e3, cfg.radius_prior_sigma_m, cfg.lean_prior_sigma, cfg.lean_prior_sigma, cfg.taper_prior_sigma]
        )
    )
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
        A[:2, 6 * k + 3 : 6 * k + 6] = R[:2] / len(nodes)
        A[2, 6 * k : 6 * k + 3] = R[2] / len(nodes)
    cov = A @ joint @ A.T
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return {
        "shift_sigma_m": [round(float(sig[0]), 4), round(float(sig[1]), 4)],
        "turn_sigma_deg": round(float(np.degrees(sig[2])), 4),
        "poses": int(len(nodes)),
        "seconds": round(time.perf_counter() - t0, 2),
    }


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


def optimize(
    trajectory: Trajectory,
    constraints: StemConstraints,
    cfg: GraphConfig,
    initial_poses=None,
    initial_landmarks: F64 | None = None,
    kernel_m: float | None = None,
    coarse: bool = False,
    placement_nodes: I64 | None = None,
) -> GraphResult:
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

    t0 = time.perf_counter()
    base, values, motion, transitions = build_graph(trajectory, constraints, cfg, initial_poses, initial_landmarks)
    kernel_m = cfg.observation_kernel_m if kernel_m is None else kernel_m
    t_build = time.perf_counter() - t0
    t1 = time.perf_counter()
    solved = _relinearise_until_still(gtsam, base, values, transitions, trajectory, constraints, cfg, kernel_m, coarse)
    t_solve = time.perf_counter() - t1
    placement = (
        _run_with_big_stack(lambda: stand_placement(gtsam, solved.graph, solved.values, placement_nodes))
        if placement_nodes is not None and len(placement_nodes)
        else None
    )
    n = len(trajectory)
    from scipy.spatial.transform import Rotation

    quat = Rotation.from_matrix(solved.rotations).as_quat()
    landmarks = _landmark_array(gtsam, solved.values, constraints.n_landmarks)
    stats = _solve_stats(n, constraints, solved, t_build, t_solve)
    if placement is not None:
        stats["stand_placement"] = placement
    logger.info(
        "graph: %d poses, %d factors, error %.4g -> %.4g, %d relinearisations, %d LM iterations (%.1f s)",
        n,
        stats["factors"],
        solved.initial_error,
        solved.final_error,
        solved.relinearisations,
        solved.iterations,
        t_solve,
    )
    return GraphResult(trajectory.with_poses(solved.translations, quat), landmarks, motion, stats)


@dataclass(frozen=True)
class _Solved:
    """Where the outer loop of :func:`optimize` stopped."""

    values: Any  # gtsam.Values: the poses, landmarks and error states
    graph: Any  # gtsam.NonlinearFactorGraph: the last relinearisation
    terms: StemTerms  # the stem terms of the last relinearisation
    jumps: int | None  # error transitions the last relinearisation downweighted (None: independent anchors)
    initial_error: float
    final_error: float
    relinearisations: int
    iterations: int  # the solver's, over every relinearisation
    last_update_m: float  # the largest pose update of the last solve
    rotations: F64  # (n, 3, 3) of the poses
    translations: F64  # (n, 3)


def _relinearise_until_still(
    gtsam,
    base,
    values,
    transitions: ErrorTransitions | None,
    trajectory: Trajectory,
    constraints: StemConstraints,
    cfg: GraphConfig,
    kernel_m: float,
    coarse: bool,
) -> _Solved:
    """Step 5's outer loop: linearise the stem terms at the current estimate, solve, repeat until no
    pose moves by more than ``graph.convergence_m`` (20 times that in the ``coarse`` round) or
    ``graph.max_iterations`` times."""
    params_gn, params_lm = _solver_params(gtsam, cfg)
    nodes = constraints.node
    initial_error = final_error = float("nan")
    inner = 0
    step = float("inf")
    R_all, t_all = _pose_arrays(gtsam, values)
    heights = stem_heights(trajectory, constraints)
    for outer in range(1, cfg.max_iterations + 1):
        landmarks = _landmark_array(gtsam, values, constraints.n_landmarks)
        terms = linearize_stem_terms(R_all[nodes], t_all[nodes], landmarks, constraints, heights, cfg, kernel_m, coarse)
        graph, jumps = _relinearised_graph(gtsam, base, values, terms, landmarks, constraints, transitions, cfg)
        if outer == 1:
            initial_error = float(graph.error(values))
            # One METIS ordering per round: the graph's structure is the same in every relinearisation.
            ordering = gtsam.Ordering.MetisNonlinearFactorGraph(graph)
            params_gn.setOrdering(ordering)
            params_lm.setOrdering(ordering)
        values, iterations, final_error = _run_with_big_stack(
            lambda graph=graph, values=values: _solve_once(gtsam, graph, values, cfg, params_gn, params_lm)
        )
        inner += int(iterations)
        final_error = float(final_error)
        if not np.isfinite(final_error):
            raise OptimizationError(
                f"the optimization diverged (error {final_error}); "
                "check the trajectory's 1-sigma columns and the [graph] section"
            )
        R_new, t_new = _pose_arrays(gtsam, values)
        step = float(np.max(np.linalg.norm(t_new - t_all, axis=1)))
        R_all, t_all = R_new, t_new
        logger.debug(
            "relinearisation %d: %d LM iterations, error %.4g, largest pose update %.2e m",
            outer,
            iterations,
            final_error,
            step,
        )
        # The coarse round only has to bring the passes within the next, tighter gate.
        if step < cfg.convergence_m * (COARSE_CONVERGENCE_FACTOR if coarse else 1.0):
            break
    return _Solved(values, graph, terms, jumps, initial_error, final_error, outer, inner, step, R_all, t_all)


def _solver_params(gtsam, cfg: GraphConfig):
    """Gauss-Newton and Levenberg–Marquardt parameters, both ordered by METIS.

    With the stems linearised, each solve is nearly linear: Gauss-Newton converges in a few steps and
    costs one elimination each; Levenberg-Marquardt takes over if a step ever raises the error.
    """
    params_gn, params_lm = gtsam.GaussNewtonParams(), gtsam.LevenbergMarquardtParams()
    for params in (params_gn, params_lm):
        params.setOrderingType("METIS")  # COLAMD on a 100k+ chain recurses past the default stack
        params.setMaxIterations(cfg.lm_iterations)
        params.setRelativeErrorTol(cfg.relative_error_tol)
    return params_gn, params_lm


def _landmark_array(gtsam, values, n_landmarks: int) -> F64:
    """(k, 6) the landmarks in ``values``."""
    from gtsam.symbol_shorthand import L

    return np.array([values.atVector(L(j)) for j in range(n_landmarks)]).reshape(-1, LANDMARK_DIM)


def _relinearised_graph(
    gtsam,
    base,
    values,
    terms: StemTerms,
    landmarks: F64,
    constraints: StemConstraints,
    transitions: ErrorTransitions | None,
    cfg: GraphConfig,
):
    """Steps 5 and 6 at the current estimate: the graph without its stem factors (``base``) with the
    linearised stem terms, the error prior's robust transitions and the control priors added. Returns
    it and how many transitions the Huber kernel downweighted (None without the smooth prior)."""
    graph = base.clone()
    for f in stem_factors(gtsam, terms, constraints, values):
        graph.add(f)
    jumps = None
    if transitions is not None:
        from gtsam.symbol_shorthand import S

        states = np.array([values.atVector(S(j)) for j in range(len(transitions.A_a) + 1)])
        prior_factors, jumps = transitions.factors(gtsam, states, cfg.gnss_huber_k)
        for f in prior_factors:
            graph.add(f)
    if constraints.control is not None:
        for f in constraints.control.factors(gtsam, landmarks):
            graph.add(f)
    return graph, jumps


def _solve_once(gtsam, graph, values, cfg: GraphConfig, params_gn, params_lm):
    """The relinearised graph solved from ``values``: Gauss-Newton when ``graph.solver`` says so and it
    does not raise the error, else Levenberg–Marquardt. Returns the values, iterations and error."""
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


def _solve_stats(n: int, constraints: StemConstraints, solved: _Solved, t_build: float, t_solve: float) -> dict:
    """The optimizer's statistics (report.json's ``graph`` of a round)."""
    terms = solved.terms
    return {
        "poses": n,
        "landmarks": constraints.n_landmarks,
        "observations": constraints.n_observations,
        "factors": int(solved.graph.size()),
        "initial_error": solved.initial_error,
        "final_error": solved.final_error,
        "relinearisations": solved.relinearisations,
        "iterations": solved.iterations,
        "last_update_m": solved.last_update_m,
        "observation_rms_m": {
            "median": float(np.median(terms.rms_m)) if len(terms.rms_m) else None,
            "p90": float(np.percentile(terms.rms_m, 90)) if len(terms.rms_m) else None,
        },
        "observations_downweighted": int(np.count_nonzero(terms.weight < 0.5)),
        "error_transitions_downweighted": solved.jumps,
        "control_ties": len(constraints.control.landmark) if constraints.control is not None else 0,
        "build_s": round(t_build, 3),
        "solve_s": round(t_solve, 3),
    }


__all__ = ["GraphResult", "build_graph", "gtsam_poses", "optimize", "stand_placement"]
