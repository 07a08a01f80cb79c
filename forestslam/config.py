"""The one typed configuration object, loaded from TOML (``configs/default.toml`` holds every key).

Each section is a frozen dataclass; each field is declared with :func:`param`, which records its unit,
meaning and allowed range. Loading checks unknown keys, types and ranges and names the offending key,
value and allowed range. Later pipeline stages add their sections here.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

from .errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib


def param(
    default: Any, unit: str, help: str, min: float | None = None, max: float | None = None, choices: tuple | None = None
) -> Any:
    """A config field with its unit, meaning and allowed range (inclusive)."""
    return field(default=default, metadata={"unit": unit, "help": help, "min": min, "max": max, "choices": choices})


@dataclass(frozen=True)
class IOConfig:
    chunk_points: int = param(2_000_000, "points", "points per chunk when streaming LAS/LAZ", 10_000, 100_000_000)
    time_offset_s: float = param(0.0, "s", "added to trajectory times before matching them to point gps_time")
    max_point_range_m: float = param(
        100.0,
        "m",
        "points lying a median farther than this from the scanner at their "
        "times are refused (another CRS, an offset or another survey); a few percent "
        "beyond it are warned about",
        1.0,
        100_000.0,
    )


@dataclass(frozen=True)
class GroundConfig:
    cell_m: float = param(
        0.5, "m", "DTM grid cell size; ground candidates are the lowest point of each half cell", 0.05, 10.0
    )
    coarse_cell_m: float = param(
        4.0,
        "m",
        "coarsest cell of the coarse-to-fine ground filter: wider than the largest "
        "patch without ground returns (shrubs, boulders)",
        0.1,
        100.0,
    )
    window_cells: int = param(
        2, "cells", "half-width of the local plane window at every level, in that level's cells", 1, 10
    )
    tolerance_m: float = param(
        0.10,
        "m",
        "a candidate this far above the local ground plane is not ground, at the "
        "finest level (doubles per coarser level)",
        0.01,
        5.0,
    )
    final_window_m: float = param(1.5, "m", "width of the window of the plane fitted at each DTM node", 0.1, 20.0)
    refine_band_m: float = param(
        0.15,
        "m",
        "second pass: points within this height of the first surface refit each node (0: one pass, lowest points only)",
        0.0,
        2.0,
    )
    refine_min_points: int = param(
        10, "points", "second pass: fewest ground points for a node's own-cell plane (else its 3 x 3 cells)", 3, 100000
    )
    point_tolerance_m: float = param(0.15, "m", "points within this height of the DTM are classified ground", 0.0, 5.0)

    def __post_init__(self) -> None:
        if self.coarse_cell_m < self.cell_m:
            raise ConfigError(
                f"ground.coarse_cell_m = {self.coarse_cell_m} m must not be below ground.cell_m = {self.cell_m} m"
            )
        if self.final_window_m < self.cell_m:
            raise ConfigError(
                f"ground.final_window_m = {self.final_window_m} m must not be below ground.cell_m = {self.cell_m} m"
            )


@dataclass(frozen=True)
class SliceConfig:
    correction_min_m: float = param(
        1.0,
        "m",
        "lower edge of the stem column used by the correction (Kukko et al. 2017 "
        "used one band, 3.0-3.5 m: configs/kukko2017.toml)",
        0.0,
        30.0,
    )
    correction_max_m: float = param(
        4.0, "m", "upper edge of the stem column used by the correction (below the branchy zone)", 0.0, 30.0
    )
    correction_band_m: float = param(
        3.0,
        "m",
        "height of each band of the column: every pass over a stem gives one observation per band, all of one landmark",
        0.05,
        30.0,
    )
    dbh_min_m: float = param(1.0, "m", "lower edge of the slice for DBH at 1.3 m", 0.0, 30.0)
    dbh_max_m: float = param(1.6, "m", "upper edge of the slice for DBH at 1.3 m", 0.0, 30.0)

    def __post_init__(self) -> None:
        for lo, hi in (("correction_min_m", "correction_max_m"), ("dbh_min_m", "dbh_max_m")):
            if getattr(self, lo) >= getattr(self, hi):
                raise ConfigError(
                    f"slices.{lo} = {getattr(self, lo)} m must be below slices.{hi} = {getattr(self, hi)} m"
                )
        if self.correction_band_m > self.correction_max_m - self.correction_min_m + 1e-9:
            raise ConfigError(
                f"slices.correction_band_m = {self.correction_band_m} m is taller than the column "
                f"slices.correction_min_m = {self.correction_min_m} m to slices.correction_max_m = "
                f"{self.correction_max_m} m"
            )
        if not self.dbh_min_m <= 1.3 <= self.dbh_max_m:
            raise ConfigError(
                f"the DBH slice slices.dbh_min_m = {self.dbh_min_m} m to slices.dbh_max_m = "
                f"{self.dbh_max_m} m must contain breast height, 1.3 m"
            )

    @property
    def correction_bands_m(self) -> tuple[tuple[float, float], ...]:
        """The column's bands, (lower, upper) heights above ground, bottom up; a remainder shorter than
        half a band joins the top band."""
        span = self.correction_max_m - self.correction_min_m
        n = max(1, math.floor(span / self.correction_band_m + 0.5 - 1e-9))
        edges = [self.correction_min_m + i * self.correction_band_m for i in range(n)] + [self.correction_max_m]
        return tuple((float(a), float(b)) for a, b in zip(edges[:-1], edges[1:]))


@dataclass(frozen=True)
class StemConfig:
    min_diameter_m: float = param(0.10, "m", "smallest stem diameter kept", 0.01, 3.0)
    max_diameter_m: float = param(1.5, "m", "largest stem diameter kept", 0.02, 5.0)
    min_arc_fraction: float = param(0.30, "1", "smallest fraction of the circle covered by points", 0.05, 1.0)
    normal_neighbours: int = param(16, "points", "neighbours used to estimate each point's surface normal", 5, 200)
    max_normal_z: float = param(
        0.5,
        "1",
        "points whose unit normal has a larger |z| are not stem surface (stems have near-horizontal normals)",
        0.0,
        1.0,
    )
    cluster_eps_m: float = param(
        0.10, "m", "DBSCAN neighbourhood radius when clustering stem-surface points in x, y", 0.01, 2.0
    )
    cluster_min_samples: int = param(5, "points", "DBSCAN core-point neighbour count", 1, 1000)
    min_points: int = param(20, "points", "smallest cluster fitted with a circle", 3, 100000)
    ransac_threshold_m: float = param(
        0.02,
        "m",
        "distance from the circle within which a point is an inlier; grows up to 3x with the measured noise",
        0.001,
        0.5,
    )
    ransac_iterations: int = param(200, "1", "RANSAC hypotheses per cluster", 1, 100000)
    max_inside_fraction: float = param(
        0.1,
        "1",
        "a circle with more points inside it than this fraction of its inliers is not a stem (stems are opaque)",
        0.0,
        10.0,
    )
    max_rmse_m: float = param(0.03, "m", "a circle whose inliers lie farther from it (RMS) is not a stem", 0.0005, 0.5)
    arc_bin_deg: float = param(
        20.0,
        "deg",
        "gaps between points narrower than this count as covered when measuring "
        "the arc (MLS profiles leave regular gaps)",
        1.0,
        90.0,
    )
    from_column: bool = param(
        True,
        "-",
        "stems the breast-height slice misses are looked for on the stem column "
        "(slices.correction_min_m to correction_max_m), fitted with a leaning, tapering axis and "
        "reported at 1.3 m (quality flag from_column)",
    )

    def __post_init__(self) -> None:
        if self.min_diameter_m >= self.max_diameter_m:
            raise ConfigError(
                f"stems.min_diameter_m = {self.min_diameter_m} m must be below "
                f"stems.max_diameter_m = {self.max_diameter_m} m"
            )


@dataclass(frozen=True)
class ObservationConfig:
    gap_s: float = param(
        1.0, "s", "a pause in gps_time longer than this splits a stem into observations (passes)", 0.01, 3600.0
    )
    cluster_eps_m: float = param(
        0.25,
        "m",
        "DBSCAN radius for stem candidates in the correction slice: generous, so offset arcs of one tree may join",
        0.01,
        5.0,
    )
    min_points: int = param(10, "points", "smallest observation fitted", 3, 100000)
    min_diameter_m: float = param(
        0.06, "m", "smallest observed diameter kept (stems taper: below the DBH limit at 3 m)", 0.01, 3.0
    )
    max_diameter_m: float = param(1.5, "m", "largest observed diameter kept", 0.02, 5.0)
    min_arc_fraction: float = param(
        0.10, "1", "smallest arc fraction of an observation kept (one pass often sees under half the stem)", 0.0, 1.0
    )
    max_rmse_m: float = param(
        0.02, "m", "largest RMS distance of an observation's inliers from its circle", 0.0005, 0.5
    )
    max_inside_fraction: float = param(
        0.25,
        "1",
        "most points of the same pass inside the circle, per inlier (rejects foliage; other passes may lie inside)",
        0.0,
        10.0,
    )
    prior_search_m: float = param(
        1.0,
        "m",
        "a pass too short to fit a radius borrows it from an observation whose circle lies this close",
        0.0,
        10.0,
    )
    min_height_fraction: float = param(
        0.25,
        "1",
        "an observation's inliers must span this fraction of its band's "
        "height (a stem is vertical; branch stubs and shrubs are not)",
        0.0,
        1.0,
    )
    max_span_s: float = param(
        1.0,
        "s",
        "a pass seen for longer (a spinning multi-beam scanner sees a stem for "
        "seconds) is cut into observations this long, each held by the pose at its middle",
        0.05,
        3600.0,
    )

    def __post_init__(self) -> None:
        if self.min_diameter_m >= self.max_diameter_m:
            raise ConfigError(
                f"observations.min_diameter_m = {self.min_diameter_m} m must be below "
                f"observations.max_diameter_m = {self.max_diameter_m} m"
            )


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
        "it decorrelates (derived chain densities)",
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


@dataclass(frozen=True)
class Config:
    io: IOConfig = field(default_factory=IOConfig)
    ground: GroundConfig = field(default_factory=GroundConfig)
    slices: SliceConfig = field(default_factory=SliceConfig)
    stems: StemConfig = field(default_factory=StemConfig)
    association: AssociationConfig = field(default_factory=AssociationConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    observations: ObservationConfig = field(default_factory=ObservationConfig)
    control: ControlConfig = field(default_factory=ControlConfig)


def _check_value(key: str, f: dataclasses.Field, value: Any) -> Any:
    meta = f.metadata
    expected: Any = type(f.default)
    if expected is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if expected is tuple and isinstance(value, list):
        value = tuple(value)
    if isinstance(value, bool) != (expected is bool) or not isinstance(value, expected):
        raise ConfigError(f"{key} = {value!r} must be of type {expected.__name__} ({meta.get('help', '')})")
    if expected is float and not math.isfinite(value):
        raise ConfigError(
            f"{key} = {value} is not a finite number; give a number in {meta.get('unit', '')} ({meta.get('help', '')})"
        )
    lo, hi = meta.get("min"), meta.get("max")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        allowed = (
            f"{lo} to {hi}"
            if lo is not None and hi is not None
            else (f"at least {lo}" if lo is not None else f"at most {hi}")
        )
        raise ConfigError(f"{key} = {value} {meta.get('unit', '')} is out of range; allowed {allowed}")
    choices = meta.get("choices")
    if choices and value not in choices:
        raise ConfigError(f"{key} = {value!r} is not one of {', '.join(map(repr, choices))}")
    return value


def dataclass_from_dict(cls: type, data: Mapping[str, Any], where: str = "") -> Any:
    """Build a nested frozen dataclass from TOML-like dicts, validating every key on the way.

    Fields whose default is a dataclass are sections (tables); other fields are :func:`param` values.
    Missing keys take their defaults; unknown keys, wrong types and out-of-range values raise
    :class:`ConfigError` naming the dotted key.
    """
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        key = f"{where}.{unknown[0]}" if where else unknown[0]
        close = difflib.get_close_matches(unknown[0], list(known), n=1, cutoff=0.8)
        hint = f"did you mean {close[0]}? " if close else ""
        raise ConfigError(
            f"unknown key {key}; {hint}known keys{' of [' + where + ']' if where else ''}: {', '.join(known)}"
        )
    values = {}
    for name, value in data.items():
        f = known[name]
        key = f"{where}.{name}" if where else name
        if f.default_factory is not dataclasses.MISSING and dataclasses.is_dataclass(f.default_factory):
            if not isinstance(value, Mapping):
                raise ConfigError(f"[{key}] must be a table of keys, got {value!r}")
            values[name] = dataclass_from_dict(f.default_factory, value, key)
        else:
            values[name] = _check_value(key, f, value)
    return cls(**values)


def config_from_dict(data: Mapping[str, Any]) -> Config:
    """Build a validated :class:`Config` from nested dicts; missing keys take their defaults."""
    return dataclass_from_dict(Config, data)


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file, turning every failure into a :class:`ConfigError` naming the file."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config file {path} cannot be read: {exc}") from None


def load_config(path: str | Path | None = None) -> Config:
    """Load a TOML config; ``None`` gives the built-in defaults (identical to ``configs/default.toml``)."""
    if path is None:
        return Config()
    data = read_toml(path)
    try:
        return config_from_dict(data)
    except ConfigError as exc:  # name the file: the user may keep several
        raise ConfigError(f"config file {path}: {exc}") from None


def config_to_dict(config: Config) -> dict[str, dict[str, Any]]:
    """The effective configuration as plain dicts (written next to every output)."""
    return dataclasses.asdict(config)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def config_to_toml(config: Config) -> str:
    """The effective configuration as TOML text with each key's unit and meaning as a comment."""
    lines = ["# forestslam effective configuration"]
    for section in fields(config):
        lines.append(f"\n[{section.name}]")
        sec = getattr(config, section.name)
        for f in fields(sec):
            lines.append(
                f"{f.name} = {_toml_value(getattr(sec, f.name))}  # [{f.metadata['unit']}] {f.metadata['help']}"
            )
    return "\n".join(lines) + "\n"
