"""The back-end's sections: association, the pose graph, control stems."""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import ConfigError
from .declaration import param


@dataclass(frozen=True)
class AssociationConfig:
    gates_m: tuple = param(
        (0.8, 0.3), "m", "centre gate of each associate-optimize round: loose first, tighter as the trajectory improves"
    )
    kernels_m: tuple = param(
        (0.5, 0.05), "m", "robust kernel of the stem factors in each round (first round: centre factors)"
    )
    radius_tolerance_m: float = param(
        0.06, "m", "radii of one tree's observations may differ this much (partial arcs)", 0.0, 2.0
    )
    radius_tolerance_fraction: float = param(
        0.3, "1", "... or this fraction of the radius, whichever is larger", 0.0, 5.0
    )
    ambiguity_ratio: float = param(
        1.5,
        "1",
        "another tree's observation closer than this many times the partner's distance makes an observation ambiguous",
        1.0,
        100.0,
    )
    min_separation_m: float = param(
        0.05, "m", "partner distances below this count as this (noise floor of the ambiguity test)", 0.0, 5.0
    )
    consensus_segment_s: float = param(
        10.0,
        "s",
        "first round: stretches of this length whose relative drift is found "
        "by consensus of their stems' offsets (0: off)",
        0.0,
        600.0,
    )
    consensus_radius_m: float = param(
        2.0, "m", "first round: largest drift between two passes the consensus looks for", 0.1, 20.0
    )
    consensus_tolerance_m: float = param(
        0.15, "m", "first round: offsets this close vote for the same relative drift", 0.01, 5.0
    )
    consensus_min_support: int = param(3, "trees", "first round: fewest trees agreeing on a relative drift", 2, 1000)
    consistency_window_s: float = param(
        5.0,
        "s",
        "an associated pair is judged against the pairs seen within this time of both its observations (0: off)",
        0.0,
        600.0,
    )
    consistency_tolerance_m: float = param(
        0.15,
        "m",
        "a pair whose offset differs more than this from its neighbours' median offset joins the wrong tree",
        0.01,
        10.0,
    )
    stack_gate_m: float = param(
        0.08,
        "m",
        "observations of one pass in neighbouring bands are one stem when their "
        "centres, carried along the largest lean, lie this close",
        0.005,
        2.0,
    )
    stack_lean_max: float = param(
        0.2, "m/m", "largest stem lean (tan of the angle) allowed between the bands of one stem", 0.0, 2.0
    )

    def __post_init__(self) -> None:
        if len(self.gates_m) == 0 or len(self.gates_m) != len(self.kernels_m):
            raise ConfigError(
                f"association.gates_m ({len(self.gates_m)} values) and association.kernels_m "
                f"({len(self.kernels_m)} values) must list one value per round"
            )
        for name in ("gates_m", "kernels_m"):
            for v in getattr(self, name):
                if not isinstance(v, (int, float)) or isinstance(v, bool) or not 0 < v <= 20:
                    raise ConfigError(f"association.{name} holds {v!r}; each value must be a number in (0, 20] m")
        object.__setattr__(self, "gates_m", tuple(float(v) for v in self.gates_m))
        object.__setattr__(self, "kernels_m", tuple(float(v) for v in self.kernels_m))


@dataclass(frozen=True)
class GraphConfig:
    position_random_walk_m_per_sqrt_s: float = param(
        0.0,
        "m/sqrt(s)",
        "horizontal drift density of the motion chain; 0 derives it from the trajectory's 1-sigma columns",
        0.0,
        10.0,
    )
    vertical_random_walk_m_per_sqrt_s: float = param(
        0.0, "m/sqrt(s)", "vertical drift density (used when position_random_walk is set)", 0.0, 10.0
    )
    heading_random_walk_deg_per_sqrt_s: float = param(
        0.0, "deg/sqrt(s)", "heading drift density (used when position_random_walk is set)", 0.0, 10.0
    )
    roll_pitch_random_walk_deg_per_sqrt_s: float = param(
        0.0, "deg/sqrt(s)", "roll/pitch drift density (used when position_random_walk is set)", 0.0, 10.0
    )
    drift_time_s: float = param(
        15.0,
        "s",
        "correlation time of the GNSS-IMU error (smooth model) and time over which "
        "it decorrelates (derived chain densities); 0 uses the correlation time estimated from the "
        "offsets between passes of the same stems (always reported in report.json "
        "motion_model.drift_time; measured over 6 surveys whose errors decorrelate in 12-60 s: 15 s "
        "placed the stands best on average and within their reported 2-sigma every time, the "
        "estimate and 30 s did not, bench/results/correlation_time.md)",
        0.0,
        3600.0,
    )
    drift_time_fallback_s: float = param(
        15.0,
        "s",
        "correlation time used when drift_time_s = 0 and the stems give too few pass pairs, or "
        "lags that do not span it",
        1.0,
        3600.0,
    )
    motion_stiffness: float = param(
        1.0, "1", "multiplies the derived stiffness of the motion chain (>1 stiffer)", 0.01, 100.0
    )
    motion_from_local_sigma: bool = param(
        False,
        "-",
        "derived chain densities follow the reported 1-sigma of every "
        "sample (stiff on open sky, loose under canopy; measured worse on the "
        "sample: a stiff open-sky end turned the stand 0.05 deg); false: one density "
        "from its 90th percentile",
    )
    default_sigma_xy_m: float = param(
        0.3, "m", "horizontal 1-sigma assumed when the trajectory has no sigma columns", 0.001, 10.0
    )
    default_sigma_z_m: float = param(0.15, "m", "vertical 1-sigma assumed without sigma columns", 0.001, 10.0)
    default_sigma_yaw_deg: float = param(0.2, "deg", "heading 1-sigma assumed without sigma columns", 0.0001, 10.0)
    default_sigma_roll_pitch_deg: float = param(
        0.03, "deg", "roll/pitch 1-sigma assumed without sigma columns", 0.0001, 10.0
    )
    gnss_error_model: str = param(
        "smooth",
        "-",
        "how the GNSS-IMU error is modelled: smooth (a second-order "
        "Gauss-Markov process scaled by the reported 1-sigma, correlated over drift_time_s) "
        "or independent (absolute anchors at gnss_rate_hz, gnss_sigma_scale weaker than "
        "reported)",
        choices=("smooth", "independent"),
    )
    error_knot_interval_s: float = param(
        1.0,
        "s",
        "smooth model: spacing of the poses carrying the error process (every observed pose is one too)",
        0.005,
        60.0,
    )
    error_sigma_floor_m: float = param(
        0.01, "m", "no reported position 1-sigma is taken as tighter than this", 0.0001, 10.0
    )
    error_sigma_floor_deg: float = param(
        0.002, "deg", "no reported attitude 1-sigma is taken as tighter than this", 0.00001, 10.0
    )
    gnss_rate_hz: float = param(1.0, "Hz", "independent model: rate of the absolute anchors", 0.01, 200.0)
    gnss_sigma_scale: float = param(
        10.0,
        "1",
        "independent model: anchors are this much weaker than the reported 1-sigma (errors are correlated)",
        0.1,
        1000.0,
    )
    gnss_sigma_floor_m: float = param(0.05, "m", "independent model: no anchor is tighter than this", 0.0, 10.0)
    gnss_huber_k: float = param(
        2.0,
        "sigma",
        "Huber threshold of the GNSS-IMU error against jumps: of each anchor "
        "(independent model) or, per dimension, of each transition of the smooth prior",
        0.1,
        100.0,
    )
    point_sigma_m: float = param(0.01, "m", "1-sigma of a stem point about its circle", 0.0005, 1.0)
    point_huber_m: float = param(0.02, "m", "per-point Huber threshold inside a circularity factor", 0.001, 1.0)
    max_points_per_observation: int = param(
        30, "points", "an observation weighs at most this many independent points", 1, 100000
    )
    observation_kernel_m: float = param(
        0.05,
        "m",
        "Cauchy kernel over a whole observation: RMS residual beyond which it loses weight (last round)",
        0.001,
        10.0,
    )
    centre_sigma_m: float = param(
        0.03, "m", "1-sigma of an observation's own circle centre (coarse round)", 0.001, 10.0
    )
    coarse_rate_hz: float = param(
        10.0,
        "Hz",
        "every round is solved first on the trajectory thinned to this rate (its "
        "correction, smooth over seconds, carried to every sample), the last one then on "
        "every sample; 0: every sample throughout",
        0.0,
        10000.0,
    )
    radius_prior_sigma_m: float = param(
        0.03, "m", "prior 1-sigma of a stem's radius about its observations' circle fits", 0.001, 10.0
    )
    lean_prior_sigma: float = param(
        0.05, "m/m", "prior 1-sigma of stem lean (tan of the angle) about the lean its passes show", 0.001, 10.0
    )
    taper_prior_sigma: float = param(
        0.02, "m/m", "prior 1-sigma of a stem's taper (radius change per metre of height) about zero", 0.0001, 10.0
    )
    max_iterations: int = param(
        8, "1", "relinearisations of the stem terms per round, each a Levenberg-Marquardt solve", 1, 1000
    )
    solver: str = param(
        "gauss_newton",
        "-",
        "solver of each relinearised graph: gauss_newton (one elimination per "
        "step; Levenberg-Marquardt takes over if a step raises the error) or levenberg_marquardt",
        choices=("gauss_newton", "levenberg_marquardt"),
    )
    lm_iterations: int = param(
        1, "1", "solver iterations per relinearisation (the stems are relinearised anyway; one step is enough)", 1, 1000
    )
    convergence_m: float = param(
        0.0005, "m", "a round ends when no pose moves more than this in a relinearisation", 0.0, 1.0
    )
    relative_error_tol: float = param(1e-5, "1", "stop when the error changes less than this fraction", 0.0, 1.0)

    @property
    def correlation_time_s(self) -> float:
        """The GNSS-IMU error's correlation time: drift_time_s, or its fallback while it is still to be
        estimated (drift_time_s = 0; the rounds replace it with the estimate)."""
        return self.drift_time_s if self.drift_time_s > 0 else self.drift_time_fallback_s


@dataclass(frozen=True)
class ControlConfig:
    sigma_m: float = param(
        0.02, "m", "1-sigma of a control stem's surveyed position at 1.3 m, where its row gives no sigma_xy", 0.001, 1.0
    )
    search_m: float = param(
        1.0,
        "m",
        "control stems are looked for this far from the corrected stems, before their common offset is known",
        0.05,
        20.0,
    )
    match_m: float = param(
        0.15,
        "m",
        "once that offset is removed, a control stem is tied to the one stem this close (none or two: left out)",
        0.01,
        5.0,
    )
    dbh_tolerance_m: float = param(
        0.05, "m", "a control stem and its stem may differ this much in DBH (or 20 %, whichever is larger)", 0.0, 2.0
    )
    min_support: int = param(
        2, "stems", "fewest control stems agreeing on the common offset (fewer given: all of them)", 1, 1000
    )
    min_ties: int = param(
        1,
        "stems",
        "fewest ties applied (fewer given: all of them); 2 refuses a lone tie, which nothing checks",
        1,
        1000,
    )
    huber_k: float = param(
        2.0, "sigma", "Huber threshold of a control tie: a wrong survey value bends the block less", 0.1, 100.0
    )
