"""The verdict on a correction: what the stems constrained, whether the correction stays within the
input's own 1-σ, and where the stand's absolute position comes from, in plain words for the report."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from ..geometry.pose import Trajectory

F64 = NDArray[np.float64]

CONSTRAINED_WINDOW_S = 5.0  # a pose within this of an associated observation counts as constrained


OPEN_SKY_SIGMA_M = 0.05  # reported horizontal 1-sigma of a GNSS fix good enough to hold the stand in place


FAR_FROM_OPEN_SKY_M = 30.0  # beyond this a stand's far end hangs on its heading: 0.1° there is > 5 cm


def horizontal_sigma(trajectory: Trajectory, default_m: float) -> F64:
    """(n,) horizontal 1-σ per sample: the trajectory's own, else the configured default."""
    if trajectory.sigma_xyz_m is None:
        return np.full(len(trajectory), default_m)
    return np.hypot(*trajectory.sigma_xyz_m[:, :2].T) / np.sqrt(2)


def _constrained_mask(trajectory: Trajectory, times_s: F64) -> NDArray[np.bool_]:
    """Samples within CONSTRAINED_WINDOW_S of an associated observation."""
    if len(times_s) == 0:
        return np.zeros(len(trajectory), bool)
    t = np.sort(times_s)
    i = np.clip(np.searchsorted(t, trajectory.time_s), 1, len(t) - 1)
    nearest = np.minimum(np.abs(trajectory.time_s - t[i - 1]), np.abs(trajectory.time_s - t[i]))
    return nearest <= CONSTRAINED_WINDOW_S


def _stretches(mask: NDArray[np.bool_], time_s: F64, min_s: float) -> list[list[float]]:
    """[start, end] (s from the first sample) of the runs of ``mask`` lasting at least ``min_s``."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    out = []
    for a, b in zip(edges[::2], edges[1::2]):
        if time_s[b - 1] - time_s[a] >= min_s:
            out.append([round(float(time_s[a] - time_s[0]), 1), round(float(time_s[b - 1] - time_s[0]), 1)])
    return out


def correction_verdict(
    source: Trajectory, target: Trajectory, used_times_s: F64, control_ties: int = 0, placement: dict | None = None
) -> dict:
    """What was and was not constrained, and whether the correction stays within what the input's
    own 1-σ allows; plain-words ``summary`` lines for the report and the command line.

    A correction beyond 3× the reported 1-σ is not impossible (a reported σ can be optimistic), but it
    is where a wrong association would show: those stretches are listed for a look.
    """
    constrained = _constrained_mask(source, used_times_s)
    free = _stretches(~constrained, source.time_s, 10.0)
    dh = np.hypot(*(target.xyz_m - source.xyz_m)[:, :2].T)
    out: dict = {"constrained_fraction": round(float(constrained.mean()), 4), "unconstrained_stretches_s": free}
    lines = [
        f"{100 * constrained.mean():.0f} % of the survey lies within {CONSTRAINED_WINDOW_S:.0f} s of a stem "
        f"seen on two passes; elsewhere the trajectory keeps its input shape, bent only smoothly"
    ]
    if free:
        lines.append(f"{len(free)} stretch(es) of 10 s or more without such stems, e.g. {free[0][0]}-{free[0][1]} s")
    if source.sigma_xyz_m is not None:
        sig = np.maximum(horizontal_sigma(source, 0.0), 1e-3)
        over_sigma, line = _correction_over_sigma(dh / sig, source.time_s)
        out.update(over_sigma)
        lines.append(line)
        absolute = _absolute_reference(source.time_s, target.xyz_m[:, :2], sig, used_times_s)
        absolute = _held_by(absolute, control_ties, placement)
        out["absolute_reference"] = absolute
        lines.append(absolute["summary"])
        if "placement" in absolute:
            lines.append(absolute["placement"])
        if "orientation" in absolute:
            lines.append(absolute["orientation"])
    out["summary"] = lines
    return out


def _correction_over_sigma(ratio: F64, time_s: F64) -> tuple[dict, str]:
    """The correction over the reported horizontal 1-σ (``ratio`` per sample): its p95 and maximum and
    the stretches beyond 3 σ, and the summary line saying so."""
    beyond = _stretches(ratio > 3.0, time_s, 0.5)
    entries = {
        "correction_over_sigma": {
            "p95": round(float(np.percentile(ratio, 95)), 2),
            "max": round(float(ratio.max()), 2),
        },
        "beyond_3_sigma_stretches_s": beyond,
    }
    if beyond:
        line = (
            f"the correction exceeds 3x the trajectory's reported 1-sigma in {len(beyond)} stretch(es), "
            f"e.g. {beyond[0][0]}-{beyond[0][1]} s: check the stems there"
        )
    else:
        line = f"the correction stays within 3x the trajectory's reported 1-sigma (p95 {np.percentile(ratio, 95):.1f}x)"
    return entries, line


def _held_by(absolute: dict, control_ties: int, placement: dict | None) -> dict:
    """:func:`_absolute_reference`'s account, with what else holds the block: the control stems tied to
    it (``control_ties``), and what the graph's posterior knows of its common shift and turn."""
    absolute = dict(absolute)
    if control_ties:
        # Surveyed stems hold the block now, not only the GNSS around it.
        absolute.update(
            control_stems_tied=control_ties,
            summary=(
                f"absolute position: held by {control_ties} control stem(s) tied to the stand, with "
                f"{absolute['open_sky_before_s']:.0f} s of open-sky GNSS before the stems and "
                f"{absolute['open_sky_after_s']:.0f} s after"
            ),
        )
        if control_ties >= 2:  # two tied stems hold the block's heading as well
            absolute.pop("orientation", None)
    if placement is not None:
        sx, sy = placement["shift_sigma_m"]
        absolute.update(
            stand_shift_sigma_m=[sx, sy],
            stand_turn_sigma_deg=placement["turn_sigma_deg"],
            placement=(
                f"the stand's common shift has a posterior 1-sigma of {100 * sx:.1f} cm (x) "
                f"and {100 * sy:.1f} cm (y), its turn {placement['turn_sigma_deg']:.3f} deg "
                "(the graph's marginal covariance): its absolute place is known no better"
            ),
        )
    return absolute


def _absolute_reference(time_s: F64, xy_m: F64, sigma_h_m: F64, used_times_s: F64) -> dict:
    """Where the stand's absolute position comes from. Stems tie the passes to each other, not to the
    map: the block they form sits where the GNSS puts it, held mostly by the open-sky stretches on
    either side. Measured on the simulator (bench_correct), the corrected stand's common offset is about
    the open-sky GNSS's own error, so that is the honest expectation to state. Its orientation is held
    the same way: where all open sky lies at one end, the far end's position rests on the heading (a
    dense scene measured with open sky at the west end only: the block turned 0.15°, 20 cm 80 m away)."""
    open_sky = sigma_h_m <= OPEN_SKY_SIGMA_M
    dt = np.diff(time_s, append=time_s[-1])
    t0, t1 = (float(used_times_s.min()), float(used_times_s.max())) if len(used_times_s) else (np.inf, -np.inf)
    before = float(dt[open_sky & (time_s < t0)].sum())
    after = float(dt[open_sky & (time_s > t1)].sum())
    stand = (time_s >= t0) & (time_s <= t1)
    canopy_sigma = float(np.median(sigma_h_m[stand])) if stand.any() else float(np.median(sigma_h_m))
    out: dict[str, Any] = {
        "open_sky_sigma_m": OPEN_SKY_SIGMA_M,
        "open_sky_before_s": round(before, 1),
        "open_sky_after_s": round(after, 1),
        "median_sigma_among_stems_m": round(canopy_sigma, 3),
    }
    if before + after > 0:
        best = float(np.median(sigma_h_m[open_sky]))
        out["summary"] = (
            f"absolute position: held by {before:.0f} s of open-sky GNSS before the stems and "
            f"{after:.0f} s after (reported 1-sigma <= {100 * OPEN_SKY_SIGMA_M:.0f} cm, "
            f"median {100 * best:.1f} cm); "
            "stems fix the passes to each other, so the stand's absolute error is about that GNSS's"
        )
        if stand.any():
            reach = float(cKDTree(xy_m[open_sky]).query(xy_m[stand])[0].max())
            per_tenth_deg = reach * np.radians(0.1)
            out.update(
                stand_reach_from_open_sky_m=round(reach, 1), far_end_move_per_0_1_deg_heading_m=round(per_tenth_deg, 3)
            )
            if reach > FAR_FROM_OPEN_SKY_M:
                out["orientation"] = (
                    f"orientation: the stand reaches {reach:.0f} m from the nearest open-sky fix, "
                    "where its position rests on the heading "
                    f"(0.1 deg = {100 * per_tenth_deg:.0f} cm there): leave the stand into the open "
                    "on its far side to hold both ends"
                )
    else:
        out["summary"] = (
            f"absolute position: no open-sky GNSS (reported 1-sigma <= {100 * OPEN_SKY_SIGMA_M:.0f} cm) "
            f"before or after the stems: the stand rests on GNSS under canopy (median 1-sigma "
            f"{canopy_sigma:.2f} m), so expect an absolute offset of that order; start and end the "
            "survey in the open"
        )
    return out
