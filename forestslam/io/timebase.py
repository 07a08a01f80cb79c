"""GPS time bases of point clouds and trajectories: recognise them, convert them, check that they overlap.

LAS ``gps_time`` is either GPS week seconds (seconds of the GPS week, 0 … 604 800 s) or adjusted
standard GPS time (GPS time − 1e9 s; about 4.5e8 … 4.8e8 s in 2026), as bit 0 of the header's global
encoding says. Trajectories come in either, and sometimes in raw standard GPS time (~1.4e9 s). When
the time spans of a cloud and its trajectory do not overlap, :func:`check_time_overlap` names the
likely cause and the ``io.time_offset_s`` value (added to trajectory times) that would fix it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import TimeBaseError

Times = NDArray[np.float64]  # (n,) seconds

SECONDS_PER_WEEK = 604_800
ADJUSTED_STANDARD_OFFSET_S = 1_000_000_000  # adjusted standard GPS time = GPS time − 1e9 s
LEAP_SECONDS_GPS_MINUS_UTC_S = 18  # since 2017-01-01

WEEK_SECONDS = "week_seconds"
ADJUSTED_STANDARD = "adjusted_standard"
STANDARD = "standard"
UNKNOWN = "unknown"
TIME_TYPES = (WEEK_SECONDS, ADJUSTED_STANDARD, STANDARD, UNKNOWN)

_TYPE_LABEL = {
    WEEK_SECONDS: "GPS week seconds",
    ADJUSTED_STANDARD: "adjusted standard GPS time",
    STANDARD: "standard GPS time",
    UNKNOWN: "an unrecognised time base",
}
# Raw standard GPS seconds between GPS time 1e9 s (2011-09-14) and 2.5e9 s (year 2059).
_STANDARD_MAX_S = 2.5e9
_OFFSET_HINT = "set the trajectory time offset (in the TOML given to --config, config key io.time_offset_s)"


@dataclass(frozen=True)
class TimeOverlap:
    """How the time span of a cloud lies against the span of its trajectory.

    Attributes
    ----------
    cloud_span_s, trajectory_span_s : (start, end) in seconds, as given.
    overlap_span_s : (start, end) of the common part, seconds.
    overlap_s : length of the common part, seconds (0 when they only touch).
    cloud_fraction_covered : share of the cloud's span inside the trajectory's span, 0 … 1.
    cloud_time_type, trajectory_time_type : one of :data:`TIME_TYPES`.
    n_points, n_points_outside : point counts when the caller gave them, else None.
    """

    cloud_span_s: tuple[float, float]
    trajectory_span_s: tuple[float, float]
    overlap_span_s: tuple[float, float]
    overlap_s: float
    cloud_fraction_covered: float
    cloud_time_type: str
    trajectory_time_type: str
    n_points: int | None = None
    n_points_outside: int | None = None

    @property
    def complete(self) -> bool:
        """True when the whole cloud span lies inside the trajectory span."""
        return self.cloud_fraction_covered >= 1.0


def classify_time_values(t_min: float, t_max: float) -> str:
    """Name the GPS time base that times in ``[t_min, t_max]`` (seconds) most likely use.

    Returns ``"week_seconds"`` (0 … 604 800 s), ``"adjusted_standard"`` (604 800 s … 1e9 s: GPS time −
    1e9 s, i.e. years 2011–2043), ``"standard"`` (raw GPS seconds 1e9 … 2.5e9 s) or ``"unknown"``
    (negative, NaN, or a span straddling two bases).

    >>> classify_time_values(345_600.0, 349_200.0)
    'week_seconds'
    >>> classify_time_values(4.62e8, 4.62e8 + 3600)
    'adjusted_standard'
    >>> classify_time_values(1.462e9, 1.462e9 + 3600)
    'standard'
    """
    t_min, t_max = float(t_min), float(t_max)
    if not (math.isfinite(t_min) and math.isfinite(t_max)):
        return UNKNOWN
    if t_min > t_max:
        raise ValueError(f"t_min {t_min} s is after t_max {t_max} s")
    if 0.0 <= t_min and t_max <= SECONDS_PER_WEEK:
        return WEEK_SECONDS
    if SECONDS_PER_WEEK < t_min and t_max < ADJUSTED_STANDARD_OFFSET_S:
        return ADJUSTED_STANDARD
    if ADJUSTED_STANDARD_OFFSET_S <= t_min and t_max < _STANDARD_MAX_S:
        return STANDARD
    return UNKNOWN


def week_seconds_to_adjusted_standard(t_s: ArrayLike, gps_week: int) -> Times:
    """GPS week seconds of week ``gps_week`` → adjusted standard GPS time, seconds.

    adjusted = gps_week · 604 800 + week_seconds − 1e9. The integer part is formed exactly, so no
    precision is lost to the ~1.4e9 s intermediate.

    >>> float(week_seconds_to_adjusted_standard(198_400.0, 2417))
    462000000.0
    """
    return np.asarray(t_s, dtype=np.float64) + float(_week_start_adjusted_s(gps_week))


def adjusted_standard_to_week_seconds(t_s: ArrayLike, gps_week: int | None = None) -> tuple[Times, int]:
    """Adjusted standard GPS time → (GPS week seconds, GPS week).

    ``gps_week`` defaults to the week of the earliest time, so a survey that crosses the end of the
    week keeps continuous times (above 604 800 s) instead of wrapping to 0.
    """
    t = np.asarray(t_s, dtype=np.float64)
    if gps_week is None:
        if t.size == 0 or not np.isfinite(np.min(t)):
            raise ValueError("the GPS week cannot be derived from empty or non-finite times")
        gps_week = gps_week_of_adjusted_standard(float(np.min(t)))
    return t - float(_week_start_adjusted_s(gps_week)), int(gps_week)


def gps_week_of_adjusted_standard(t_s: float) -> int:
    """GPS week number of one adjusted standard GPS time (seconds)."""
    return int(math.floor((float(t_s) + ADJUSTED_STANDARD_OFFSET_S) / SECONDS_PER_WEEK))


def count_outside(times_s: ArrayLike, trajectory_span_s: tuple[float, float]) -> int:
    """Number of ``times_s`` (n,) outside the closed span ``(start, end)`` seconds; NaN counts as outside."""
    t = np.asarray(times_s, dtype=np.float64)
    t0, t1 = trajectory_span_s
    return int(t.size - np.count_nonzero((t >= t0) & (t <= t1)))


def check_time_overlap(
    cloud_span_s: tuple[float, float],
    trajectory_span_s: tuple[float, float],
    *,
    cloud_time_type: str | None = None,
    cloud_name: str = "cloud",
    trajectory_name: str = "trajectory",
    min_overlap_fraction: float = 0.0,
    n_points: int | None = None,
    n_points_outside: int | None = None,
    applied_offset_s: float = 0.0,
) -> TimeOverlap:
    """Check that a cloud's time span lies within its trajectory's, and say why when it does not.

    Parameters
    ----------
    cloud_span_s, trajectory_span_s : (start, end) seconds, start ≤ end; the trajectory span with
        the time offset already added.
    cloud_time_type : the cloud's time base from the LAS header's global-encoding bit
        (``"week_seconds"`` or ``"adjusted_standard"``); None → classified from the values. Values that
        clearly belong to another base override it (and the message says so).
    cloud_name, trajectory_name : names (e.g. file names) used in messages.
    min_overlap_fraction : smallest share (0 … 1) of the cloud span the trajectory must cover; the
        default 0 only rejects spans that do not overlap at all.
    n_points, n_points_outside : optional point counts (see :func:`count_outside`), reported back.
    applied_offset_s : the time offset already added to ``trajectory_span_s`` (``io.time_offset_s``);
        a suggested offset is given as the new total, so it can replace the configured value.

    Returns
    -------
    TimeOverlap
        Partial overlap is not an error: callers warn from ``cloud_fraction_covered``.

    Raises
    ------
    TimeBaseError
        When the spans do not overlap (or cover less than ``min_overlap_fraction``); the message
        names both spans and the likely cause with the offset that would fix it.
    """
    c0, c1 = _check_span(cloud_span_s, cloud_name)
    r0, r1 = _check_span(trajectory_span_s, trajectory_name)
    if cloud_time_type is not None and cloud_time_type not in TIME_TYPES:
        raise ValueError(f"cloud_time_type must be one of {TIME_TYPES}, got {cloud_time_type!r}")
    cloud_type, header_note = _cloud_time_base(c0, c1, cloud_time_type)
    traj_type = classify_time_values(r0, r1)
    fraction = _covered_fraction((c0, c1), (r0, r1))
    o0, o1 = max(c0, r0), min(c1, r1)

    if fraction <= 0.0 or fraction < min_overlap_fraction:
        cause = _likely_cause((c0, c1), cloud_type, (r0, r1), traj_type, applied_offset_s)
        cloud_part = f"{cloud_name} times {_fmt_span(c0, c1)} ({_TYPE_LABEL[cloud_type]}){header_note}"
        traj_part = f"{trajectory_name} times {_fmt_span(r0, r1)} ({_TYPE_LABEL[traj_type]})"
        raise TimeBaseError(
            _overlap_failure(cloud_part, traj_part, (c0, c1), (r0, r1), fraction, min_overlap_fraction, cause)
        )

    return TimeOverlap(
        cloud_span_s=(c0, c1),
        trajectory_span_s=(r0, r1),
        overlap_span_s=(o0, max(o0, o1)),
        overlap_s=max(0.0, o1 - o0),
        cloud_fraction_covered=fraction,
        cloud_time_type=cloud_type,
        trajectory_time_type=traj_type,
        n_points=n_points,
        n_points_outside=n_points_outside,
    )


def _cloud_time_base(c0: float, c1: float, declared: str | None) -> tuple[str, str]:
    """The cloud's time base, and a note when the header declares another than its values show."""
    value_type = classify_time_values(c0, c1)
    if declared is not None and value_type not in (UNKNOWN, declared):
        # The header's encoding bit is wrong surprisingly often; the values decide the diagnosis.
        note = f" (its header declares {_TYPE_LABEL[declared]}, but the values look like {_TYPE_LABEL[value_type]})"
        return value_type, note
    return declared or value_type, ""


def _overlap_failure(
    cloud_part: str,
    traj_part: str,
    cloud_span_s: tuple[float, float],
    trajectory_span_s: tuple[float, float],
    fraction: float,
    min_overlap_fraction: float,
    cause: str,
) -> str:
    """The message of spans that do not overlap (enough): both spans, and the likely cause or what to check."""
    (c0, c1), (r0, r1) = cloud_span_s, trajectory_span_s
    if fraction <= 0.0:
        where = f"{cloud_part} do not overlap {traj_part}"
    else:
        where = (
            f"only {fraction:.1%} of {cloud_part} lie within {traj_part}, below the required {min_overlap_fraction:.1%}"
        )
    if not cause and fraction <= 0.0:
        gap_s = c0 - r1 if c0 > r1 else r0 - c1
        cause = (
            f"the spans are {gap_s:.3f} s apart and no usual cause (week seconds vs standard time, "
            f"1e9 s, leap seconds, time zone) explains it: check that both come from the same "
            f"survey, or if they differ by a known constant, {_OFFSET_HINT}"
        )
    elif not cause:
        cause = (
            "check that the trajectory covers the whole survey, or if the two differ by a known "
            f"constant, {_OFFSET_HINT}"
        )
    return f"{where}; {cause}."


def partial_overlap_cause(overlap: TimeOverlap) -> str:
    """For a cloud only partly inside its trajectory's span: a clause naming a usual offset (leap seconds,
    a time zone, 1e9 s, the GPS week) that would cover the whole cloud, or "" when none would.

    >>> o = check_time_overlap((4.62e8, 4.62e8 + 60), (4.62e8 - 18, 4.62e8 + 42))
    >>> partial_overlap_cause(o)[:45]
    'shifting the trajectory by +18 s would cover '
    """
    if overlap.complete:
        return ""
    return _likely_cause(
        overlap.cloud_span_s, overlap.cloud_time_type, overlap.trajectory_span_s, overlap.trajectory_time_type
    )


# --- helpers -----------------------------------------------------------------------------------------
def _week_start_adjusted_s(gps_week: int) -> int:
    """Adjusted standard time of the start of GPS week ``gps_week``, as an exact integer."""
    if isinstance(gps_week, bool) or int(gps_week) != gps_week or gps_week < 0:
        raise ValueError(f"gps_week must be a non-negative whole number, got {gps_week!r}")
    return int(gps_week) * SECONDS_PER_WEEK - ADJUSTED_STANDARD_OFFSET_S


def _check_span(span_s: tuple[float, float], name: str) -> tuple[float, float]:
    t0, t1 = (float(v) for v in span_s)
    if not (math.isfinite(t0) and math.isfinite(t1)):
        raise TimeBaseError(f"{name} time span {t0}–{t1} s is not finite")
    if t0 > t1:
        raise TimeBaseError(f"{name} time span starts at {t0:.6f} s, after its end {t1:.6f} s")
    return t0, t1


def _covered_fraction(cloud: tuple[float, float], traj: tuple[float, float]) -> float:
    """Share of the cloud span inside the trajectory span (a zero-length cloud is 1 inside, 0 outside)."""
    (c0, c1), (r0, r1) = cloud, traj
    if c1 == c0:
        return 1.0 if r0 <= c0 <= r1 else 0.0
    return max(0.0, min(c1, r1) - max(c0, r0)) / (c1 - c0)


def _fmt_span(t0: float, t1: float) -> str:
    return f"{t0:.3f}–{t1:.3f} s"


def _set_offset(offset_s: float, applied_s: float) -> str:
    """The hint with the total offset to configure: the shift still needed plus the one already applied."""
    now = f" (instead of the {applied_s:+.3f} s set now)" if applied_s else ""
    return f"{_OFFSET_HINT} = {applied_s + offset_s:+.0f} s{now}"


def _likely_cause(
    cloud: tuple[float, float], cloud_type: str, traj: tuple[float, float], traj_type: str, applied_s: float = 0.0
) -> str:
    """One clause naming the likely cause of disjoint spans and the offset that fixes it, or ""."""
    types = {cloud_type, traj_type}
    if WEEK_SECONDS in types and types & {ADJUSTED_STANDARD, STANDARD}:
        return _week_cause(cloud, cloud_type, traj, traj_type, applied_s)
    if types == {ADJUSTED_STANDARD, STANDARD}:
        offset_s = float(ADJUSTED_STANDARD_OFFSET_S if cloud_type == STANDARD else -ADJUSTED_STANDARD_OFFSET_S)
        if _covered_fraction(cloud, (traj[0] + offset_s, traj[1] + offset_s)) <= 0.0:
            return ""
        standard_side, adjusted_side = ("cloud", "trajectory") if cloud_type == STANDARD else ("trajectory", "cloud")
        return (
            f"the {standard_side} is in standard GPS time and the {adjusted_side} in adjusted standard GPS "
            f"time (standard − 1e9 s): they differ by exactly 1e9 s, so {_set_offset(offset_s, applied_s)}"
        )
    return _constant_offset_cause(cloud, traj, applied_s)


def _week_cause(
    cloud: tuple[float, float], cloud_type: str, traj: tuple[float, float], traj_type: str, applied_s: float
) -> str:
    """One side in week seconds, the other in (adjusted) standard time: the week's start is the offset."""
    week_side, abs_side = ("cloud", "trajectory") if cloud_type == WEEK_SECONDS else ("trajectory", "cloud")
    absolute_type, absolute = (traj_type, traj) if cloud_type == WEEK_SECONDS else (cloud_type, cloud)
    base_s = ADJUSTED_STANDARD_OFFSET_S if absolute_type == ADJUSTED_STANDARD else 0
    week = int(math.floor((absolute[0] + base_s) / SECONDS_PER_WEEK))
    week_start_s = float(week * SECONDS_PER_WEEK - base_s)  # in the absolute side's time base
    offset_s = -week_start_s if cloud_type == WEEK_SECONDS else week_start_s
    clause = (
        f"the {week_side} is in GPS week seconds and the {abs_side} in {_TYPE_LABEL[absolute_type]}; "
        f"they differ by the start of the GPS week, which no constant offset fixes without knowing the "
        f"survey's GPS week: convert one into the other's time base (week_seconds_to_adjusted_standard "
        f"with the GPS week), or"
    )
    if _covered_fraction(cloud, (traj[0] + offset_s, traj[1] + offset_s)) > 0.0:
        return (
            f"{clause} {_set_offset(offset_s, applied_s)} if both were recorded in GPS week {week} (the "
            f"{abs_side}'s week, with which they would overlap)"
        )
    return (
        f"{clause} {_OFFSET_HINT}; the {abs_side} lies in GPS week {week}, but even within that week the "
        f"spans do not overlap, so check that both come from the same survey"
    )


def _constant_offset_cause(cloud: tuple[float, float], traj: tuple[float, float], applied_s: float = 0.0) -> str:
    """Leap seconds (18 s) or a time zone (whole or half hours, maybe with the leap seconds) that fits.

    Simpler explanations win when several offsets would cover the cloud: leap seconds alone, then whole
    hours, then half hours, then hours with leap seconds; the smallest offset within each.
    """
    leap = float(LEAP_SECONDS_GPS_MINUS_UTC_S)
    candidates = [(0, sign * leap, "the 18 leap seconds between GPS time and UTC") for sign in (1, -1)]
    for half_hours in (k for k in range(-28, 29) if k):
        zone = f"a time-zone shift of {half_hours / 2:+g} h"
        candidates.append((1 if half_hours % 2 == 0 else 2, half_hours * 1800.0, zone))
        candidates += [
            (3, half_hours * 1800.0 + sign * leap, f"{zone} plus the 18 leap seconds (local time kept in UTC)")
            for sign in (1, -1)
        ]
    fitting = [
        (rank, abs(offset_s), offset_s, why)
        for rank, offset_s, why in candidates
        if _covered_fraction(cloud, (traj[0] + offset_s, traj[1] + offset_s)) >= 0.999
    ]
    if not fitting:
        return ""
    rank, _, offset_s, why = min(fitting)
    utc_note = "; if one of the two is kept in UTC rather than GPS time, add ±18 s as well" if rank in (1, 2) else ""
    return (
        f"shifting the trajectory by {offset_s:+.0f} s would cover the cloud, which looks like {why}: "
        f"{_set_offset(offset_s, applied_s)}{utc_note}"
    )
