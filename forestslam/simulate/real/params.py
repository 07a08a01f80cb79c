"""How the synthetic survey of a real cloud is laid out, scanned and disturbed."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ...config import _check_value, param
from ...errors import ConfigError
from ..scene import GnssSection


@dataclass(frozen=True)
class ResimulationParams:
    """How the synthetic survey of a real cloud is laid out, scanned and disturbed.

    Lanes: ``lane_y_m`` when given (the cloud's local frame); else ``lane_count`` lanes, ``lane_spacing_m``
    apart (0: spread from ``lane_margin_m`` outside the cloud's south edge to as far outside its north
    edge), lanes inside the cloud moved to the clearest walking line within a quarter spacing.
    """

    lane_count: int = param(3, "1", "lanes across the cloud, back and forth (when lane_y_m is empty)", 1, 100)
    lane_spacing_m: float = param(0.0, "m", "distance between lanes (0: spread across the cloud's width)", 0.0, 100.0)
    lane_y_m: tuple = param(
        (), "m", "explicit lane y positions in the cloud's local frame (overrides count and spacing)"
    )
    lane_margin_m: float = param(
        1.0, "m", "first and last automatic lane lie this far outside the cloud's y extent", -50.0, 50.0
    )
    lane_overrun_m: float = param(3.0, "m", "lanes run this far beyond the cloud's x extent before turning", 0.5, 50.0)
    road_offset_m: float = param(15.0, "m", "open road this far west (or east) of the lanes' ends", 2.0, 500.0)
    road_length_m: float = param(20.0, "m", "open road driven before entering and after leaving the stand", 0.0, 1000.0)
    speed_mps: float = param(1.0, "m/s", "walking speed on the lanes (backpack-like)", 0.2, 10.0)
    rate_hz: float = param(200.0, "Hz", "trajectory sampling rate", 10.0, 2000.0)
    profile_rate_hz: float = param(50.0, "Hz", "2-D profiles per second", 1.0, 500.0)
    angular_step_deg: float = param(0.25, "deg", "angle between beams within a profile", 0.02, 10.0)
    min_range_m: float = param(0.5, "m", "closest return", 0.0, 10.0)
    max_range_m: float = param(30.0, "m", "farthest return", 1.0, 1000.0)
    blind_sector_deg: float = param(60.0, "deg", "sector around nadir hidden by the operator", 0.0, 180.0)
    point_footprint_m: float = param(
        0.08,
        "m",
        "surface patch a real point stands for when it hides what lies behind it (0: nearest per bin only)",
        0.0,
        1.0,
    )
    sensor_height_m: float = param(1.6, "m", "scanner (body origin) height above ground", 0.3, 5.0)
    canopy_margin_m: float = param(
        3.0,
        "m",
        "the canopy over the cloud reaches this far beyond its extent (crowns overhang the edge lanes)",
        0.0,
        100.0,
    )
    gnss: GnssSection = field(default_factory=lambda: GnssSection(canopy_sigma_xy_m=0.35, degrade_s=5.0))
    origin_m: tuple = param((385000.0, 6790000.0, 0.0), "m", "EPSG:3067 world position of the cloud's local (0, 0, 0)")
    gps_week: int = param(2450, "week", "GPS week of the survey", 0, 5000)
    start_sow_s: float = param(302400.0, "s", "GPS seconds of week at the survey start", 0.0, 604800.0)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name != "gnss":
                object.__setattr__(self, f.name, _check_value(f"resimulation.{f.name}", f, getattr(self, f.name)))
        for f in dataclasses.fields(self.gnss):
            _check_value(f"resimulation.gnss.{f.name}", f, getattr(self.gnss, f.name))
        if len(self.origin_m) != 3:
            raise ConfigError(f"resimulation.origin_m must have 3 values (x, y, z), got {len(self.origin_m)}")
        lanes = np.asarray(self.lane_y_m, dtype=np.float64)
        if lanes.size and not np.all(np.diff(lanes) >= 1.0):
            raise ConfigError(
                f"resimulation.lane_y_m = {list(self.lane_y_m)} m must increase by at least 1 m "
                "from lane to lane (the U-turns between them turn left)"
            )
        if self.min_range_m >= self.max_range_m:
            raise ConfigError(
                f"resimulation.min_range_m = {self.min_range_m} m must be below "
                f"resimulation.max_range_m = {self.max_range_m} m"
            )
