"""Stems in the corrected cloud: the front-end's breast-height slice and stem column moved with a
correction field, and the stems fitted again there (all of them, or only near given points); the
double stems measured on the way."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from ..config import Config
from ..geometry.pose import CorrectionField, Trajectory
from .passes import ReportData, report_data
from .run import FrontEnd
from .slices import SlicePoints
from .stems import StemFits, fit_stems

F64 = NDArray[np.float64]


def refit_stems(fe: FrontEnd, source: Trajectory, target: Trajectory, cfg: Config) -> StemFits:
    """Refit the stems on the DBH slice reprojected with the corrected trajectory."""
    field = CorrectionField.between(source, target)
    return _refit(fe, moved_dbh_slice(fe, field), cfg, field)


def refit_stems_and_double_stems(
    fe: FrontEnd, source: Trajectory, target: Trajectory, cfg: Config
) -> tuple[StemFits, ReportData]:
    """The refitted stems and the double stems measured on them (report data), from one moved slice."""
    field = CorrectionField.between(source, target)
    moved = moved_dbh_slice(fe, field)
    stems = _refit(fe, moved, cfg, field)
    sl = fe.dbh_slice
    before, after, times = (
        (sl.xyz_m, moved.xyz_m, moved.gps_time_s)
        if moved is not None and sl is not None and moved.gps_time_s is not None
        else (np.empty((0, 3)), np.empty((0, 3)), np.empty(0))
    )
    return stems, report_data(before, after, times, source.span_s[0], stems, fe.stems, gap_s=cfg.observations.gap_s)


def moved_dbh_slice(fe: FrontEnd, field: CorrectionField) -> SlicePoints | None:
    """The front-end's DBH slice as the corrected cloud has it (points outside the span stay), or None
    when there is no slice with times."""
    sl = fe.dbh_slice
    if sl is None or len(sl) == 0 or sl.gps_time_s is None:
        return None
    xyz = field.apply(sl.xyz_m, sl.gps_time_s)
    return SlicePoints(xyz, sl.gps_time_s, fe.ground.height_above_ground(xyz), sl.index)


def refit_stems_near(fe: FrontEnd, field: CorrectionField, xy_m: F64, reach_m: float, cfg: Config) -> StemFits:
    """The stems of the DBH slice as ``field`` moves it, refitted only within ``reach_m`` (a square)
    of the points ``xy_m``: a few control stems need a few hundredths of the slice."""
    moved = moved_dbh_slice(fe, field)
    if moved is None:
        return fe.stems
    dist, _ = cKDTree(xy_m).query(moved.xyz_m[:, :2], distance_upper_bound=reach_m, p=np.inf)
    near = np.isfinite(dist)
    mask = fe.dbh_surface_mask[near] if fe.dbh_surface_mask is not None else None
    return fit_stems(moved.subset(near), fe.ground, cfg.stems, cfg.slices, origin_m=fe.origin_m, surface_mask=mask)


def _refit(fe: FrontEnd, moved: SlicePoints | None, cfg: Config, field: CorrectionField | None = None) -> StemFits:
    if moved is None:
        return fe.stems
    column = None
    if fe.column is not None and field is not None and fe.column.gps_time_s is not None:
        xyz = field.apply(fe.column.xyz_m, fe.column.gps_time_s)
        column = SlicePoints(xyz, fe.column.gps_time_s, fe.ground.height_above_ground(xyz), fe.column.index)
    return fit_stems(
        moved,
        fe.ground,
        cfg.stems,
        cfg.slices,
        origin_m=fe.origin_m,
        surface_mask=fe.dbh_surface_mask,
        column=column,
        column_surface_mask=fe.column_surface_mask if column is not None else None,
    )
