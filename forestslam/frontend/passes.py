"""Double stems, before and after: the DBH-slice points of each stem, pass by pass.

A tree scanned on two passes of a drifting trajectory shows two offset arcs ("double stem"); the
correction should make them one circle. Per stem of the corrected cloud this takes the DBH-slice
points on its circle, splits them into passes by gaps in gps_time, fits each pass's circle centre
(radius fixed to the stem's) before and after the correction, and measures the largest
pass-to-pass centre offset. A few stems with the largest offset before are kept, with their points,
for the report's figures; all of it fits in a small ``report_data.npz`` so the report can be rebuilt
from the output folder alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..geometry.circles import fit_circle_geometric
from ..geometry.clusters import split_by_time_gaps
from .stems import StemFits

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

SURFACE_BAND_M = 0.08  # slice points this close to a stem's circle (after the correction) are its surface
MIN_PASS_POINTS = 15  # a pass with fewer points on the stem gives no centre
BEFORE_SEARCH_M = 1.0  # stems of the uncorrected cloud this close to a stem are drawn as its "before" circles
CROP_HALF_M = 4.5  # the 3D view shows the slice this far around the first example stem
MAX_3D_POINTS = 40_000  # ... thinned to at most this many points


@dataclass(frozen=True)
class ExampleStem:
    """One stem's DBH-slice points before and after, centred on the corrected stem.

    Attributes
    ----------
    stem_id : id of the stem in stems.csv.
    centre_xy_m : (2,) corrected stem centre, local metres; every xy below is relative to it.
    radius_m : corrected stem radius.
    before_xyz_m, after_xyz_m : (k, 3) the same points before and after (xy relative, z local).
    pass_of_point : (k,) 0, 1, … the pass of each point.
    pass_centres_before_m, pass_centres_after_m : (p, 2) fitted centre of each pass, relative.
    before_circles : (c, 3) x, y (relative), radius of the stems the uncorrected cloud had here.
    pass_start_s : (p,) start time of each pass, seconds from the survey start.
    """

    stem_id: int
    centre_xy_m: F64
    radius_m: float
    before_xyz_m: F64
    after_xyz_m: F64
    pass_of_point: I64
    pass_centres_before_m: F64
    pass_centres_after_m: F64
    before_circles: F64
    pass_start_s: F64

    @property
    def offset_before_m(self) -> float:
        return _largest_distance(self.pass_centres_before_m)

    @property
    def offset_after_m(self) -> float:
        return _largest_distance(self.pass_centres_after_m)


@dataclass(frozen=True)
class ReportData:
    """What the report needs from a correction that the output files do not hold.

    Attributes
    ----------
    origin_m : (3,) local origin of every coordinate, world metres.
    stem_id : (s,) stems of the corrected cloud seen on 2+ passes in the DBH slice.
    passes : (s,) passes with enough points on each.
    offset_before_m, offset_after_m : (s,) largest pass-to-pass centre offset before and after, metres.
    examples : stems kept with their points (largest offset before first).
    slice_before_xyz_m, slice_after_xyz_m : (q, 3) DBH-slice points around the first example, local.
    slice_time_s : (q,) their times from the survey start, seconds.
    """

    origin_m: F64
    stem_id: I64
    passes: I64
    offset_before_m: F64
    offset_after_m: F64
    examples: tuple[ExampleStem, ...] = ()
    slice_before_xyz_m: F64 = field(default_factory=lambda: np.empty((0, 3)))
    slice_after_xyz_m: F64 = field(default_factory=lambda: np.empty((0, 3)))
    slice_time_s: F64 = field(default_factory=lambda: np.empty(0))

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Flat name → array, for ``numpy.savez`` (points as float32: mm over the few metres kept)."""
        out: dict[str, np.ndarray] = {
            "origin_m": self.origin_m,
            "stem_id": self.stem_id,
            "passes": self.passes,
            "offset_before_m": self.offset_before_m,
            "offset_after_m": self.offset_after_m,
            "examples": np.array(len(self.examples)),
            "slice_before_xyz_m": self.slice_before_xyz_m.astype(np.float32),
            "slice_after_xyz_m": self.slice_after_xyz_m.astype(np.float32),
            "slice_time_s": self.slice_time_s.astype(np.float32),
        }
        for k, ex in enumerate(self.examples):
            for name in ExampleStem.__dataclass_fields__:
                value = np.asarray(getattr(ex, name))
                out[f"example{k}_{name}"] = value.astype(np.float32) if name.endswith("xyz_m") else value
        return out

    @staticmethod
    def from_arrays(arrays) -> "ReportData":
        """Inverse of :meth:`to_arrays` (e.g. from ``numpy.load``)."""
        a = {k: np.asarray(arrays[k]) for k in arrays}
        examples = []
        for k in range(int(a.get("examples", 0))):
            values: dict[str, Any] = {name: a[f"example{k}_{name}"] for name in ExampleStem.__dataclass_fields__}
            values["stem_id"], values["radius_m"] = int(values["stem_id"]), float(values["radius_m"])
            for name in ("before_xyz_m", "after_xyz_m"):
                values[name] = values[name].astype(np.float64)
            examples.append(ExampleStem(**values))
        return ReportData(
            a["origin_m"],
            a["stem_id"].astype(np.int64),
            a["passes"].astype(np.int64),
            a["offset_before_m"],
            a["offset_after_m"],
            tuple(examples),
            a["slice_before_xyz_m"].astype(np.float64),
            a["slice_after_xyz_m"].astype(np.float64),
            a["slice_time_s"].astype(np.float64),
        )


def _largest_distance(xy: F64) -> float:
    if len(xy) < 2:
        return float("nan")
    d = xy[:, None, :] - xy[None, :, :]
    return float(np.sqrt((d**2).sum(axis=2)).max())


def _pass_centre(xy: F64, start_xy: F64, radius_m: float) -> F64:
    centre, _, _ = fit_circle_geometric(xy, start_xy, radius_m, huber_m=0.02, fix_radius=True)
    return centre


def _stem_passes(after_xy: F64, times: F64, centre: F64, radius: float, near: I64, gap_s: float) -> list[I64]:
    """Rows of the points on one stem's surface, one array per pass with enough points."""
    d = np.hypot(*(after_xy[near] - centre).T)
    on = near[np.abs(d - radius) < SURFACE_BAND_M]
    if len(on) < 2 * MIN_PASS_POINTS:
        return []
    return [on[run] for run in split_by_time_gaps(times[on], gap_s) if len(run) >= MIN_PASS_POINTS]


def report_data(
    slice_xyz_m: F64,
    slice_after_xyz_m: F64,
    slice_gps_time_s: F64,
    time_origin_s: float,
    stems_after: StemFits,
    stems_before: StemFits,
    *,
    gap_s: float = 1.0,
    n_examples: int = 2,
) -> ReportData:
    """Pass-to-pass offsets of every stem seen on 2+ passes, and a few example stems with their points.

    Parameters
    ----------
    slice_xyz_m : (n, 3) DBH-slice points of the uncorrected cloud, local metres.
    slice_after_xyz_m : (n, 3) the same points as the corrected cloud has them (the correction field
        applied: the slice the corrected stems were fitted on).
    slice_gps_time_s : (n,) their times.
    time_origin_s : time of the survey's start; the example passes' times are given from it.
    stems_after : stems of the corrected cloud (the circles the passes are measured on).
    stems_before : stems of the uncorrected cloud (drawn as the "before" circles).
    gap_s : a pause longer than this splits a stem's points into passes.
    n_examples : stems kept with their points.
    """
    from scipy.spatial import cKDTree

    origin = np.asarray(stems_after.origin_m, dtype=np.float64)
    empty = ReportData(origin, np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0), np.empty(0))
    xyz = np.asarray(slice_xyz_m, dtype=np.float64)
    times = np.asarray(slice_gps_time_s, dtype=np.float64)
    if len(xyz) == 0 or len(stems_after) == 0:
        return empty
    after = np.asarray(slice_after_xyz_m, dtype=np.float64)
    t0 = float(time_origin_s)
    sl = _Slice(xyz, after, times, cKDTree(after[:, :2]))
    rows = _pass_centres(sl, stems_after, gap_s)
    if not rows:
        return empty
    offset_before = np.array([_largest_distance(r[2]) for r in rows])
    offset_after = np.array([_largest_distance(r[3]) for r in rows])
    examples = [
        _example_stem(sl, rows[k], stems_after, stems_before, t0)
        for k in np.argsort(-offset_before, kind="stable")[:n_examples]
    ]
    # The 3D view: the slice around the first example, thinned with a fixed seed.
    c = examples[0].centre_xy_m
    crop = np.flatnonzero(np.all(np.abs(after[:, :2] - c) <= CROP_HALF_M, axis=1))
    if len(crop) > MAX_3D_POINTS:
        crop = np.sort(np.random.default_rng(0).choice(crop, MAX_3D_POINTS, replace=False))
    return ReportData(
        origin,
        np.array([stems_after.id[r[0]] for r in rows], dtype=np.int64),
        np.array([len(r[1]) for r in rows], dtype=np.int64),
        offset_before,
        offset_after,
        tuple(examples),
        xyz[crop],
        after[crop],
        times[crop] - t0,
    )


@dataclass(frozen=True)
class _Slice:
    """The DBH slice before (``xyz``) and after (``after``) the correction, its times, and the x, y tree
    of its corrected points."""

    xyz: F64
    after: F64
    times: F64
    tree: Any  # scipy.spatial.cKDTree


#: (stem row, the rows of its points per pass, each pass's centre before (p, 2), after (p, 2))
_PassRow = tuple[int, list[I64], F64, F64]


def _pass_centres(sl: _Slice, stems_after: StemFits, gap_s: float) -> list[_PassRow]:
    """Every corrected stem seen on 2+ passes, with its passes and their centres before and after."""
    rows = []
    for s in range(len(stems_after)):
        centre, radius = stems_after.xy_m[s], float(stems_after.radius_m[s])
        near = np.asarray(sl.tree.query_ball_point(centre, radius + SURFACE_BAND_M), dtype=np.int64)
        passes = _stem_passes(sl.after[:, :2], sl.times, centre, radius, near, gap_s)
        if len(passes) < 2:
            continue
        # Before: start each pass's fit where its points moved from, so a 0.5 m drift is no problem.
        c_before = np.array(
            [
                _pass_centre(sl.xyz[p, :2], centre + (sl.xyz[p, :2] - sl.after[p, :2]).mean(axis=0), radius)
                for p in passes
            ]
        )
        c_after = np.array([_pass_centre(sl.after[p, :2], centre, radius) for p in passes])
        rows.append((s, passes, c_before, c_after))
    return rows


def _example_stem(sl: _Slice, row: _PassRow, stems_after: StemFits, stems_before: StemFits, t0: float) -> ExampleStem:
    """One stem kept with its points: its neighbourhood's points of its passes, before and after, and
    the uncorrected cloud's circles nearby; times from ``t0``."""
    s, passes, c_before, c_after = row
    times = sl.times
    centre = stems_after.xy_m[s]
    near = np.asarray(sl.tree.query_ball_point(centre, float(stems_after.radius_m[s]) + 0.25), dtype=np.int64)
    order = np.argsort(times[near], kind="stable")
    near = near[order]
    # Each point of the neighbourhood takes the pass its time falls in (by the passes' time windows).
    windows = np.array([[times[p].min(), times[p].max()] for p in passes])
    pass_of = np.full(len(near), -1, np.int64)
    for j, (a, b) in enumerate(windows):
        pass_of[(times[near] >= a - 1e-6) & (times[near] <= b + 1e-6)] = j
    keep = near[pass_of >= 0]

    def rel(p):
        return np.column_stack([p[:, :2] - centre, p[:, 2]])

    close = np.hypot(*(stems_before.xy_m - centre).reshape(-1, 2).T) < BEFORE_SEARCH_M
    before_circles = np.column_stack([stems_before.xy_m[close] - centre, stems_before.radius_m[close]])
    return ExampleStem(
        int(stems_after.id[s]),
        centre.copy(),
        float(stems_after.radius_m[s]),
        rel(sl.xyz[keep]),
        rel(sl.after[keep]),
        pass_of[pass_of >= 0],
        c_before - centre,
        c_after - centre,
        before_circles,
        windows[:, 0] - t0,
    )


def pass_offset_summary(data: ReportData) -> dict:
    """{stems, before: {median, mean, p95, max}, after: {...}} of the pass-to-pass offsets, metres."""

    def stats(v: F64) -> dict:
        if len(v) == 0:
            return {"median": None, "mean": None, "p95": None, "max": None}
        return {
            "median": float(np.median(v)),
            "mean": float(v.mean()),
            "p95": float(np.percentile(v, 95)),
            "max": float(v.max()),
        }

    return {
        "stems": int(len(data.stem_id)),
        "before": stats(data.offset_before_m),
        "after": stats(data.offset_after_m),
        "definition": "largest distance between the circle centres of one stem's passes in the DBH slice "
        "(radius fixed to the corrected stem's), metres",
    }
