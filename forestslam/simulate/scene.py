"""Scene descriptions for the simulator: a plot, its stand, the platform, the scanner and the GNSS-IMU.

Scenes live as TOML in ``configs/scenes/NAME.toml``, scanner presets (:func:`with_scanner`) in
``configs/scanners/NAME.toml``; every key is declared here with unit, meaning and range, and validated
like the pipeline config.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from ..config import dataclass_from_dict, param, read_toml
from ..errors import ConfigError

SCENES_DIR = Path(__file__).resolve().parents[2] / "configs" / "scenes"
SCANNERS_DIR = SCENES_DIR.parent / "scanners"
SCANNER_KINDS = ("profiler", "spinning")


@dataclass(frozen=True)
class PlotSection:
    size_x_m: float = param(60.0, "m", "plot length along the driving lanes (grows with --duration)", 5.0, 20000.0)
    size_y_m: float = param(40.0, "m", "plot width across the lanes", 5.0, 2000.0)
    origin_e_m: float = param(385000.0, "m", "EPSG:3067 easting of the plot's south-west corner")
    origin_n_m: float = param(6790000.0, "m", "EPSG:3067 northing of the plot's south-west corner")
    base_height_m: float = param(120.0, "m", "terrain height at the plot corner")


@dataclass(frozen=True)
class TerrainSection:
    slope_deg: float = param(2.0, "deg", "mean terrain slope", 0.0, 40.0)
    slope_azimuth_deg: float = param(30.0, "deg", "direction of steepest ascent, clockwise from north", -360.0, 360.0)
    relief_m: float = param(0.4, "m", "amplitude of rolling relief (wavelengths 10-40 m)", 0.0, 10.0)
    micro_relief_m: float = param(
        0.04, "m", "amplitude of micro-relief (wavelengths 0.8-3 m: hummocks, stones)", 0.0, 0.5
    )


@dataclass(frozen=True)
class StandSection:
    density_per_ha: float = param(500.0, "stems/ha", "stems with DBH above dbh_min_m", 10.0, 5000.0)
    species: tuple = param(("pine",), "-", "species mix, drawn with species_weights (pine, spruce, birch)")
    species_weights: tuple = param((1.0,), "1", "relative frequency of each species")
    dbh_mean_m: float = param(0.22, "m", "mean DBH", 0.02, 1.5)
    dbh_sd_m: float = param(0.07, "m", "standard deviation of DBH", 0.0, 1.0)
    dbh_min_m: float = param(0.04, "m", "smallest stem simulated (saplings below 10 cm included)", 0.01, 1.0)
    dbh_max_m: float = param(0.55, "m", "largest stem", 0.05, 2.0)
    min_spacing_m: float = param(1.4, "m", "smallest distance between stems", 0.3, 20.0)
    lean_max_deg: float = param(3.0, "deg", "largest stem lean (uniform in 0..max)", 0.0, 20.0)
    bark_roughness_m: float = param(0.003, "m", "amplitude of bark relief around the smooth stem", 0.0, 0.03)
    dead_branch_probability: float = param(
        0.3, "1", "probability that a whorl below the crown keeps dead branches", 0.0, 1.0
    )
    shrubs_per_ha: float = param(600.0, "1/ha", "undergrowth shrubs (turbid spheroids 0.2-1.6 m tall)", 0.0, 20000.0)
    trail_half_width_m: float = param(1.5, "m", "no stems this close to the driving lanes", 0.3, 10.0)


@dataclass(frozen=True)
class PlatformSection:
    kind: str = param("atv", "-", "atv or backpack (sway and speed profile)", choices=("atv", "backpack"))
    speed_mps: float = param(1.5, "m/s", "cruising speed on the lanes", 0.2, 10.0)
    lane_count: int = param(3, "1", "number of lanes driven across the plot (back and forth)", 1, 200)
    road_offset_m: float = param(12.0, "m", "distance of the forest road from the plot's west edge", 2.0, 200.0)
    road_length_m: float = param(20.0, "m", "open road driven before entering and after leaving the stand", 0.0, 1000.0)
    sensor_height_m: float = param(1.9, "m", "height of the body origin (IMU) above ground", 0.3, 5.0)
    rate_hz: float = param(200.0, "Hz", "trajectory sampling rate", 10.0, 2000.0)


@dataclass(frozen=True)
class ScannerSection:
    """The scanner: a 2D profiler (one scan plane, turned by the mount angles) or a spinning multi-beam
    lidar (``beams`` channels at fixed elevations, all fired together every ``azimuth_step_deg`` while
    the head turns about the scanner's z axis). Presets live in ``configs/scanners/``."""

    kind: str = param(
        "profiler",
        "-",
        "profiler (one 2D scan plane) or spinning (multi-beam, turning about scanner z)",
        choices=SCANNER_KINDS,
    )
    profile_rate_hz: float = param(50.0, "Hz", "profiler: 2D profiles per second", 1.0, 500.0)
    angular_step_deg: float = param(0.5, "deg", "profiler: angle between beams within a profile", 0.02, 10.0)
    beams: int = param(
        16, "1", "spinning: channels, at elevations evenly from elevation_min_deg to elevation_max_deg", 1, 256
    )
    elevation_min_deg: float = param(
        -15.0, "deg", "spinning: elevation of the lowest channel above the scanner's x-y plane", -90.0, 90.0
    )
    elevation_max_deg: float = param(15.0, "deg", "spinning: elevation of the highest channel", -90.0, 90.0)
    rotation_rate_hz: float = param(10.0, "Hz", "spinning: turns of the head per second", 1.0, 50.0)
    azimuth_step_deg: float = param(0.2, "deg", "spinning: azimuth between firings (must divide 360)", 0.01, 10.0)
    mount_yaw_deg: float = param(
        -30.0,
        "deg",
        "scanner frame turned about body z (negative: to the right); "
        "profiler: scanner x is the scan-plane normal, spinning: azimuth 0",
        -90.0,
        90.0,
    )
    mount_pitch_deg: float = param(
        0.0,
        "deg",
        "then about the turned y (positive tips scanner x down and z forward: the spin axis of a spinning scanner)",
        -90.0,
        90.0,
    )
    lever_arm_m: tuple = param((0.3, 0.0, 0.4), "m", "scanner origin in the body frame (x fwd, y left, z up)")
    blind_sector_deg: float = param(
        60.0,
        "deg",
        "sector blocked by the platform/operator (profiler: around the "
        "scan plane's nadir; spinning: in azimuth around scanner -x)",
        0.0,
        180.0,
    )
    min_range_m: float = param(0.6, "m", "closest return", 0.0, 10.0)
    max_range_m: float = param(60.0, "m", "farthest return", 1.0, 1000.0)
    range_noise_m: float = param(0.006, "m", "1-sigma range noise", 0.0, 0.2)
    second_return_probability: float = param(
        0.3, "1", "chance a beam continues through foliage to a second return", 0.0, 1.0
    )
    preset: str = param(
        "", "-", "configs/scanners/ preset this section came from (simulate --scanner); empty: the scene's own scanner"
    )

    def __post_init__(self) -> None:
        if self.kind != "spinning":
            return
        if self.elevation_min_deg > self.elevation_max_deg or (
            self.beams > 1 and self.elevation_min_deg == self.elevation_max_deg
        ):
            raise ConfigError(
                f"scanner.elevation_min_deg = {self.elevation_min_deg} deg must be below "
                f"scanner.elevation_max_deg = {self.elevation_max_deg} deg for {self.beams} beams"
            )
        turns = 360.0 / self.azimuth_step_deg
        if abs(turns - round(turns)) > 1e-6:
            raise ConfigError(
                f"scanner.azimuth_step_deg = {self.azimuth_step_deg} deg must divide 360 deg "
                f"(360 / step = {turns:.4f}); e.g. {360.0 / round(turns):.6g} deg"
            )


@dataclass(frozen=True)
class GnssSection:
    open_sigma_xy_m: float = param(0.02, "m", "horizontal error 1-sigma on open road", 0.0, 5.0)
    canopy_sigma_xy_m: float = param(0.4, "m", "horizontal error 1-sigma under full canopy", 0.0, 10.0)
    open_sigma_z_m: float = param(0.03, "m", "vertical error 1-sigma on open road", 0.0, 5.0)
    canopy_sigma_z_m: float = param(0.12, "m", "vertical error 1-sigma under canopy", 0.0, 10.0)
    canopy_sigma_yaw_deg: float = param(0.2, "deg", "heading error 1-sigma under canopy", 0.0, 10.0)
    canopy_sigma_roll_pitch_deg: float = param(0.03, "deg", "roll and pitch error 1-sigma under canopy", 0.0, 5.0)
    correlation_s: float = param(30.0, "s", "correlation time of the errors", 1.0, 3600.0)
    degrade_s: float = param(8.0, "s", "time for the solution to degrade after entering the canopy", 0.1, 600.0)
    recover_s: float = param(20.0, "s", "time for the solution to reconverge on open road", 0.1, 600.0)
    jumps_per_min: float = param(0.0, "1/min", "sudden decimetre jumps of the horizontal error under canopy", 0.0, 60.0)
    jump_size_m: float = param(0.25, "m", "typical horizontal jump size", 0.0, 5.0)
    sigma_report_error: float = param(
        0.35, "1", "log-normal spread of the reported 1-sigma around the true one", 0.0, 2.0
    )


@dataclass(frozen=True)
class OutputSection:
    gps_week: int = param(2450, "week", "GPS week of the survey (2026-12-16 is week 2449)", 0, 5000)
    start_sow_s: float = param(302400.0, "s", "GPS seconds of week at the survey start", 0.0, 604800.0)
    trajectory_time_base: str = param(
        "adjusted_standard", "-", "time base of trajectory.csv", choices=("adjusted_standard", "week_seconds")
    )
    truth_labels: bool = param(True, "-", "store truth_class / truth_tree extra dimensions in survey.laz")


@dataclass(frozen=True)
class Scene:
    name: str = param("scene", "-", "scene name")
    description: str = param("", "-", "what the scene represents")
    plot: PlotSection = field(default_factory=PlotSection)
    terrain: TerrainSection = field(default_factory=TerrainSection)
    stand: StandSection = field(default_factory=StandSection)
    platform: PlatformSection = field(default_factory=PlatformSection)
    scanner: ScannerSection = field(default_factory=ScannerSection)
    gnss: GnssSection = field(default_factory=GnssSection)
    output: OutputSection = field(default_factory=OutputSection)

    def __post_init__(self) -> None:
        st = self.stand
        unknown = sorted(set(st.species) - set(SPECIES))
        if unknown:
            raise ConfigError(f"stand.species has unknown {unknown[0]!r}; known: {', '.join(SPECIES)}")
        if len(st.species) != len(st.species_weights):
            raise ConfigError(
                f"stand.species ({len(st.species)}) and stand.species_weights "
                f"({len(st.species_weights)}) must have the same length"
            )
        if st.dbh_min_m >= st.dbh_max_m:
            raise ConfigError(f"stand.dbh_min_m = {st.dbh_min_m} must be below stand.dbh_max_m = {st.dbh_max_m}")
        if len(self.scanner.lever_arm_m) != 3:
            raise ConfigError("scanner.lever_arm_m must have 3 values (x, y, z)")


@dataclass(frozen=True)
class Species:
    """Allometry of one species: Näslund height curve, crown and branch habits."""

    naslund_a: float
    naslund_b: float
    crown_base_fraction: float  # live crown starts at this fraction of tree height
    crown_radius_m: float  # crown radius of a 20 cm tree
    foliage_extinction_per_m: float
    live_branch_elevation_deg: tuple[float, float]
    whorl_spacing_m: float
    branches_per_whorl: int


SPECIES: dict[str, Species] = {
    "pine": Species(0.95, 0.205, 0.55, 1.6, 0.9, (10.0, 40.0), 0.45, 4),
    "spruce": Species(1.05, 0.195, 0.35, 1.3, 1.6, (-15.0, 10.0), 0.35, 5),
    "birch": Species(1.00, 0.215, 0.45, 1.9, 1.1, (25.0, 55.0), 0.60, 3),
}


def scene_names() -> list[str]:
    """Names of the scenes shipped in configs/scenes/."""
    return sorted(p.stem for p in SCENES_DIR.glob("*.toml"))


def load_scene(name_or_path: str | Path) -> Scene:
    """A shipped scene by name, or a scene TOML file by path."""
    path = Path(name_or_path)
    if not path.suffix:
        path = SCENES_DIR / f"{name_or_path}.toml"
        if not path.exists():
            raise ConfigError(f"unknown scene {name_or_path!r}; shipped scenes: {', '.join(scene_names())}")
    return dataclass_from_dict(Scene, read_toml(path))


def scanner_names() -> list[str]:
    """Names of the scanner presets shipped in configs/scanners/."""
    return sorted(p.stem for p in SCANNERS_DIR.glob("*.toml"))


def with_scanner(scene: Scene, name_or_path: str | Path) -> Scene:
    """The scene surveyed with a scanner preset: a shipped name (``scanner_names()``) or a TOML path.

    A preset is a ``[scanner]`` table, which replaces the scene's scanner section whole (keys it leaves
    out take their defaults, so the scanner is the same whatever the scene had), and optionally a
    ``[platform]`` table whose keys override the scene's platform one by one (a backpack scanner walks).
    ``scanner.preset`` records the name (or path) given.

    >>> with_scanner(load_scene("sparse_pine"), "backpack_spinning").scanner.beams
    16
    """
    path = Path(name_or_path)
    if not path.suffix:
        path = SCANNERS_DIR / f"{name_or_path}.toml"
        if not path.exists():
            raise ConfigError(f"unknown scanner {str(name_or_path)!r}; shipped scanners: {', '.join(scanner_names())}")
    data = read_toml(path)
    unknown = sorted(set(data) - {"scanner", "platform"})
    tables = [k for k in ("scanner", "platform") if not isinstance(data.get(k, {}), dict)]
    if tables:
        raise ConfigError(f"scanner preset {path}: [{tables[0]}] must be a table of keys")
    if unknown:
        raise ConfigError(
            f"scanner preset {path}: unknown table [{unknown[0]}]; a preset has [scanner] and optionally [platform]"
        )
    try:
        scanner = dataclass_from_dict(
            ScannerSection, {**data.get("scanner", {}), "preset": str(name_or_path)}, "scanner"
        )
        overrides = data.get("platform", {})
        checked = dataclass_from_dict(PlatformSection, overrides, "platform")
        platform = dataclasses.replace(scene.platform, **{k: getattr(checked, k) for k in overrides})
        return dataclasses.replace(scene, scanner=scanner, platform=platform)
    except ConfigError as exc:
        raise ConfigError(f"scanner preset {path}: {exc}") from None
