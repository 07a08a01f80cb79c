"""The trajectory over time: the correction against its own 1-σ, the errors against a truth."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .canvas import AFTER_COLOUR, BEFORE_COLOUR, new_figure, png_bytes

F64 = NDArray[np.float64]


def _shade(ax, time_s: F64, mask: NDArray[np.bool_] | None, label: str | None) -> None:
    if mask is None or not np.any(mask):
        return
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    starts, ends = np.flatnonzero(np.diff(m) == 1), np.flatnonzero(np.diff(m) == -1) - 1
    for n, (a, b) in enumerate(zip(starts, ends)):
        ax.axvspan(time_s[a], time_s[b], color="#2ca02c", alpha=0.22, lw=0, label=label if n == 0 else None)


def correction_png(series: dict, in_stand: NDArray[np.bool_] | None = None) -> bytes:
    """Correction (corrected − input) against time, with the GNSS-IMU's own 1-σ beside it.

    Parameters
    ----------
    series : ``accuracy.trajectory.correction.series`` of report.json: time_s, horizontal_m,
        vertical_m, heading_deg and optionally gnss_sigma_horizontal_m, gnss_sigma_vertical_m,
        gnss_sigma_heading_deg (lists or arrays, one value per sample).
    in_stand : (n,) samples where the platform is inside the stand (shaded).
    """
    s = {k: np.asarray(v, dtype=np.float64) for k, v in series.items()}
    t = s["time_s"]
    fig = new_figure(10.0, 7.0)
    axes = fig.subplots(3, 1, sharex=True)
    rows = [
        ("horizontal_m", "horizontal (m)", "√(σx²+σy²)", False),
        ("vertical_m", "vertical (m)", "σz", True),
        ("heading_deg", "heading (deg)", "σyaw", True),
    ]
    for ax, (key, ylabel, sigma_name, signed) in zip(axes, rows):
        _shade(ax, t, in_stand, "platform inside the stand")
        sigma = s.get(f"gnss_sigma_{key}")
        if sigma is not None:
            if signed:
                ax.fill_between(t, -sigma, sigma, color="0.85", lw=0, label=f"GNSS-IMU ±1-σ ({sigma_name})")
            else:
                ax.fill_between(t, 0, sigma, color="0.85", lw=0, label=f"GNSS-IMU 1-σ ({sigma_name})")
        ax.plot(t, s[key], color=AFTER_COLOUR, lw=1.4, label="correction (corrected − input)")
        if signed:
            ax.axhline(0, color="0.5", lw=0.7)
        ax.set_ylabel(ylabel)
        ax.grid(True, color="0.92")
        ax.legend(fontsize=8, loc="upper left", ncols=3)
    axes[0].set_ylim(bottom=0)
    axes[0].set_title(
        "Trajectory correction over time, with the trajectory's own 1-σ"
        + ("" if "gnss_sigma_horizontal_m" in s else " (the input has no 1-σ columns)")
    )
    axes[-1].set_xlabel("time since the start of the trajectory (s)")
    for ax in axes:
        top = ax.get_ylim()
        ax.set_ylim(top[0], top[1] + 0.25 * (top[1] - top[0]))  # room for the legend
    return png_bytes(fig)


def trajectory_error_png(error: dict) -> bytes:
    """Trajectory errors against the truth before and after the correction, over time.

    Parameters
    ----------
    error : ``accuracy.trajectory.error`` of report.json: ``series`` (time_s, before_/after_horizontal_m,
        before_/after_vertical_m, before_/after_heading_deg, in_stand) and the RMSEs under
        ``all`` and ``in_stand`` (computed on every pose, not on the thinned series).
    """
    series = error["series"]
    t = np.asarray(series["time_s"], dtype=np.float64)
    stand = np.asarray(series["in_stand"], dtype=bool)
    fig = new_figure(10.0, 7.0)
    axes = fig.subplots(3, 1, sharex=True)
    rows = [
        ("horizontal_m", "horizontal (m)", "m"),
        ("vertical_m", "vertical (m)", "m"),
        ("heading_deg", "heading (deg)", "deg"),
    ]
    for ax, (key, ylabel, unit) in zip(axes, rows):
        _shade(ax, t, stand, "platform inside the stand")
        for name, colour in (("before", BEFORE_COLOUR), ("after", AFTER_COLOUR)):
            v = np.asarray(series[f"{name}_{key}"], dtype=np.float64)
            rmse_all, rmse_in = error["all"][name][key]["rmse"], error["in_stand"][name][key]["rmse"]

            def fmt(x):
                return "n/a" if x is None else f"{x:.3f} {unit}"

            ax.plot(t, v, color=colour, lw=1.3, label=f"{name}: RMSE {fmt(rmse_all)} (in the stand {fmt(rmse_in)})")
        if key != "horizontal_m":
            ax.axhline(0, color="0.5", lw=0.7)
        ax.set_ylabel(ylabel)
        ax.grid(True, color="0.92")
        handles, labels = ax.get_legend_handles_labels()
        order = sorted(range(len(labels)), key=lambda i: labels[i].startswith("platform"))
        ax.legend([handles[i] for i in order], [labels[i] for i in order], fontsize=8, loc="upper left", ncols=3)
        lo, hi = ax.get_ylim()
        ax.set_ylim(lo, hi + 0.3 * (hi - lo))
    axes[0].set_ylim(bottom=0)
    axes[0].set_title("Trajectory error against the truth (trajectory − truth), before and after the correction")
    axes[-1].set_xlabel("time since the start of the trajectory (s)")
    return png_bytes(fig)
