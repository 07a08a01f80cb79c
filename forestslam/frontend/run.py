"""The front-end, streamed: a cloud in, its DTM, stems (DBH) and stem observations out.

Two passes over the cloud, one chunk in memory at a time (a cloud larger than memory is fine), each
decompressing only what it uses (x, y, z; then x, y, z and gps_time) and reporting its progress after each
block (16 blocks a pass or more, :func:`~forestslam.io.las_read.pass_block_points`):

1. ground candidates → first DTM (:class:`~forestslam.frontend.ground.DtmAccumulator`);
2. DTM refinement with every ground point (:class:`~forestslam.frontend.ground.DtmRefiner`), and, in the same
   pass, the breast-height slice and the correction slice (:func:`~forestslam.frontend.slices.extract_slice`,
   gathered a little wider than asked, since the refinement still moves the ground by centimetres; cut
   to the exact bands afterwards);

then stems and DBH from the breast-height slice (:func:`~forestslam.frontend.stems.fit_stems`) and one
observation per pass and band over each stem from the stem column (the correction slice)
(:func:`~forestslam.frontend.observations.build_observations`).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator, TypeVar, cast

import numpy as np
from numpy.typing import NDArray

from ..config import Config
from ..errors import InputFormatError
from ..geometry.normals import stem_surface_mask
from ..geometry.pose import Trajectory
from .ground import DtmAccumulator, DtmRefiner, GroundModel
from .observations import Observations, build_observations
from .slices import SlicePoints, extract_slice
from .stems import StemFits, fit_stems

__all__ = ["FrontEnd", "detect_stems", "run_frontend", "run_frontend_points"]

logger = logging.getLogger(__name__)

T = TypeVar("T")

#: progress(stage, done, total): stage "ground" or "slices", counts in points, then "stems", in steps.
Progress = Callable[[str, int, int], None]
#: chunks(with_time) -> iterable of (xyz_m (n, 3), gps_time_s (n,) or None, start); times None unless with_time.
Chunks = Callable[[bool], Iterable[tuple[NDArray[np.float64], NDArray[np.float64] | None, int]]]

_SLICE_MARGIN_M = 0.1  # slices are gathered this much wider than asked, then cut on the final DTM
_DBH_MARGIN_M = 0.3  # ... the DBH slice wider still: each stem cuts it again at its own ground


@dataclass(frozen=True)
class FrontEnd:
    """What the front-end found in one cloud.

    Attributes
    ----------
    ground : the DTM.
    stems : stems with DBH at 1.3 m.
    observations : one circle per pass over each stem in the correction slice (None when the cloud
        has no gps_time or observations were not asked for).
    origin_m : (3,) local origin of every coordinate above, world metres.
    points : points read per pass.
    dbh_slice_points, correction_slice_points : points in the two slices.
    dbh_slice : the breast-height slice itself (gathered 0.3 m wider on both sides; heights above the
        final DTM), e.g. to refit the stems after a trajectory correction moved its points.
    dbh_surface_mask : (dbh_slice_points,) its stem-surface points, for such a refit.
    column, column_surface_mask : the stem column (heights above the final DTM) and its stem-surface
        points, when stems were also looked for on it (``stems.from_column``), for the same refit.
    """

    ground: GroundModel
    stems: StemFits
    observations: Observations | None
    origin_m: NDArray[np.float64]
    points: int
    dbh_slice_points: int
    correction_slice_points: int
    dbh_slice: SlicePoints | None = None
    dbh_surface_mask: NDArray[np.bool_] | None = None
    column: SlicePoints | None = None
    column_surface_mask: NDArray[np.bool_] | None = None


def detect_stems(
    las_path: str | os.PathLike, config: Config | None = None, progress: Progress | None = None
) -> StemFits:
    """Stems and their DBH in a LAS/LAZ cloud, streamed twice (DTM, then slices).

    Parameters
    ----------
    las_path : the cloud.
    config : configuration; defaults when None.
    progress : optional ``progress(stage, done_points, total_points)`` callback.

    Returns
    -------
    StemFits
        In the cloud's local frame (``origin_m``: the header minimum floored to 100 m).
    """
    return run_frontend(las_path, config, progress=progress, observe=False).stems


def run_frontend(
    las_path: str | os.PathLike,
    config: Config | None = None,
    trajectory: Trajectory | None = None,
    progress: Progress | None = None,
    observe: bool = True,
) -> FrontEnd:
    """DTM, stems and observations of a LAS/LAZ cloud, streamed in two passes.

    Parameters
    ----------
    las_path : the cloud.
    config : configuration; defaults when None.
    trajectory : for the observations' body-frame points (optional).
    progress : optional ``progress(stage, done_points, total_points)`` callback.
    observe : also build the stem observations (needs gps_time).

    Returns
    -------
    FrontEnd
    """
    from ..io.las_header import read_las_info
    from ..io.las_read import iter_point_chunks, pass_block_points

    cfg = config if config is not None else Config()
    info = read_las_info(las_path)
    if info.point_count == 0:
        raise InputFormatError(f"{info.path} holds no points")
    origin = info.default_origin()
    block_points = pass_block_points(info.point_count, cfg.io.chunk_points)  # 16 blocks or more: a moving bar

    def chunks(with_time: bool) -> Iterator[tuple[NDArray[np.float64], NDArray[np.float64] | None, int]]:
        # Only the layers asked for are decompressed: x, y, z always, gps_time with_time.
        blocks = iter_point_chunks(las_path, block_points, origin_m=origin, gps_time=with_time)
        for block in _read_ahead(blocks):
            yield block.xyz_m, block.gps_time_s, block.start

    return _frontend(chunks, info.point_count, origin, cfg, trajectory, progress, observe and info.has_gps_time)


def run_frontend_points(
    xyz_m: NDArray[np.float64],
    gps_time_s: NDArray[np.float64] | None,
    config: Config | None = None,
    trajectory: Trajectory | None = None,
    origin_m=None,
    progress: Progress | None = None,
    observe: bool = True,
) -> FrontEnd:
    """:func:`run_frontend` on points already in memory ((n, 3) local metres and (n,) times), chunked alike."""
    from ..io.las_read import pass_block_points

    cfg = config if config is not None else Config()
    xyz_m = np.asarray(xyz_m, dtype=np.float64)
    origin = np.zeros(3) if origin_m is None else np.asarray(origin_m, dtype=np.float64)
    step = pass_block_points(len(xyz_m), cfg.io.chunk_points)

    def chunks(with_time: bool):
        for start in range(0, len(xyz_m), step):
            t = None if gps_time_s is None or not with_time else gps_time_s[start : start + step]
            yield xyz_m[start : start + step], t, start

    return _frontend(chunks, len(xyz_m), origin, cfg, trajectory, progress, observe and gps_time_s is not None)


def _frontend(
    chunks: Chunks,
    total: int,
    origin: NDArray[np.float64],
    cfg: Config,
    trajectory: Trajectory | None,
    progress: Progress | None,
    observe: bool,
) -> FrontEnd:
    # 1. Ground candidates, streamed (coordinates only).
    first = _first_dtm(chunks, total, cfg, progress)
    # 2. The DTM refined, and the two slices (with their times), in one more pass.
    ground, dbh_slice, corr = _refined_dtm_and_slices(chunks, total, first, cfg, progress, observe)
    # 3-4. Stems and DBH; one observation per pass and band over each stem (a stage of a few steps).
    found = _stems_and_observations(dbh_slice, corr, ground, origin, cfg, trajectory, progress)
    observations = found.observations
    logger.info(
        "front-end: %d points, %d stems, %s observations",
        total,
        len(found.stems),
        "no" if observations is None else len(observations),
    )
    return FrontEnd(
        ground,
        found.stems,
        observations,
        origin,
        total,
        len(dbh_slice),
        0 if corr is None else len(corr),
        dbh_slice,
        found.surface,
        found.column,
        found.column_surface,
    )


@dataclass(frozen=True)
class _Found:
    """What steps 3-4 give: stems, observations, and the surface masks and column the stems used."""

    stems: StemFits
    observations: Observations | None
    surface: NDArray[np.bool_]
    column: SlicePoints | None
    column_surface: NDArray[np.bool_] | None


def _stems_and_observations(
    dbh_slice: SlicePoints,
    corr: SlicePoints | None,
    ground: GroundModel,
    origin: NDArray[np.float64],
    cfg: Config,
    trajectory: Trajectory | None,
    progress: Progress | None,
) -> _Found:
    """Steps 3-4, reported as stage "stems" in steps: the surface normals of each slice, the stem fits,
    the observations."""
    sl, st = cfg.slices, cfg.stems
    steps = 2 + 2 * (corr is not None)
    tick = _ticker("stems", steps, progress)
    corr_surface = (
        stem_surface_mask(corr.xyz_m, st.normal_neighbours, st.max_normal_z) if corr is not None and len(corr) else None
    )
    if corr is not None:
        tick()
    # 3. Stems and DBH at 1.3 m; where the breast-height slice misses one, the taller column shows it.
    surface = stem_surface_mask(dbh_slice.xyz_m, st.normal_neighbours, st.max_normal_z)
    tick()
    column = corr if st.from_column and corr_surface is not None else None
    column_surface = corr_surface if column is not None else None
    stems = fit_stems(
        dbh_slice,
        ground,
        st,
        sl,
        origin_m=origin,
        gap_s=cfg.observations.gap_s,
        surface_mask=surface,
        column=column,
        column_surface_mask=column_surface,
    )
    tick()
    # 4. One observation per pass and band over each stem, in the stem column.
    observations = None
    if corr is not None:
        observations = build_observations(
            corr,
            cfg.observations,
            st,
            trajectory,
            origin_m=origin,
            bands_m=sl.correction_bands_m,
            surface_mask=corr_surface,
        )
        tick()
    return _Found(stems, observations, surface, column, column_surface)


def _ticker(stage: str, total: int, progress: Progress | None) -> Callable[[], None]:
    """``tick()``: one more of ``total`` steps of ``stage`` done (and 0 of them reported now)."""
    done = 0
    if progress is not None:
        progress(stage, 0, total)

    def tick() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(stage, done, total)

    return tick


def _first_dtm(chunks: Chunks, total: int, cfg: Config, progress: Progress | None) -> GroundModel:
    """Step 1: the first DTM from the ground candidates of one streamed pass (coordinates only)."""
    acc = DtmAccumulator(cfg.ground)
    done = 0
    if progress is not None:
        progress("ground", 0, total)
    for xyz, _, _ in chunks(False):
        acc.add(xyz)
        done += len(xyz)
        if progress is not None:
            progress("ground", done, total)
    try:
        return acc.finish()
    except ValueError as exc:  # no point, or none a ground surface can rest on
        raise InputFormatError(f"no ground surface could be built from the {total:,} points: {exc}") from None


def _refined_dtm_and_slices(
    chunks: Chunks, total: int, first: GroundModel, cfg: Config, progress: Progress | None, observe: bool
) -> tuple[GroundModel, SlicePoints, SlicePoints | None]:
    """Step 2, one more streamed pass (with times): the DTM refined, the breast-height slice and (to
    ``observe``) the stem column, each gathered wider on the first DTM and cut again on the final one."""
    sl = cfg.slices
    refine = cfg.ground.refine_band_m > 0
    refiner = DtmRefiner(first, cfg.ground) if refine else None
    dbh_parts, corr_parts = [], []
    done = 0
    if progress is not None:
        progress("slices", 0, total)
    for xyz, t, start in chunks(True):
        hag = first.height_above_ground(xyz)  # once per chunk, for the refinement and both slices
        if refiner is not None:
            refiner.add(xyz, hag)
        dbh_parts.append(
            extract_slice(xyz, t, first, sl.dbh_min_m - _DBH_MARGIN_M, sl.dbh_max_m + _DBH_MARGIN_M, start, hag)
        )
        if observe:
            corr_parts.append(
                extract_slice(
                    xyz,
                    t,
                    first,
                    sl.correction_min_m - _SLICE_MARGIN_M,
                    sl.correction_max_m + _SLICE_MARGIN_M,
                    start,
                    hag,
                )
            )
        done += len(xyz)
        if progress is not None:
            progress("slices", done, total)
    ground = refiner.finish() if refiner is not None else first
    dbh_slice = _recut(
        SlicePoints.concatenate(dbh_parts), ground, sl.dbh_min_m - _DBH_MARGIN_M, sl.dbh_max_m + _DBH_MARGIN_M
    )
    corr = (
        _recut(SlicePoints.concatenate(corr_parts), ground, sl.correction_min_m, sl.correction_max_m)
        if observe
        else None
    )
    return ground, dbh_slice, corr


def _read_ahead(items: Iterable[T]) -> Iterator[T]:
    """The items of ``items``, each next one produced in a thread while the caller works on this one.

    lazrs holds the GIL while it decompresses (measured), so what overlaps the next chunk's read is the
    GIL-free part of the work on this one (the numba kernels of the DTM and the slices); at most two
    chunks are in memory. Errors of the reader surface where the item would have been.
    """
    from concurrent.futures import ThreadPoolExecutor

    it = iter(items)
    end = object()
    with ThreadPoolExecutor(1, thread_name_prefix="forestslam-read") as pool:
        pending = pool.submit(next, it, end)
        while (item := pending.result()) is not end:
            pending = pool.submit(next, it, end)
            yield cast(T, item)  # not the end marker, so one of the items


def _recut(points: SlicePoints, model: GroundModel, lo_m: float, hi_m: float) -> SlicePoints:
    """Heights above the final DTM, and only the points in [lo_m, hi_m) of it."""
    if len(points) == 0:
        return points
    hag = model.height_above_ground(points.xyz_m)
    keep = (hag >= lo_m) & (hag < hi_m)
    return SlicePoints(
        points.xyz_m[keep],
        None if points.gps_time_s is None else points.gps_time_s[keep],
        hag[keep],
        points.index[keep],
    )
