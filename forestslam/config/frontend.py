"""The front-end's sections: reading the cloud, ground, slices, stems, observations."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..errors import ConfigError
from .declaration import param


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
