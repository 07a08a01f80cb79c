"""Histograms of the matched stems' position and DBH errors, before and after the correction."""

from __future__ import annotations

import numpy as np

from .canvas import AFTER_COLOUR, BEFORE_COLOUR, new_figure, png_bytes


def error_histograms_png(histograms: dict, stats: dict, gate_m: float) -> bytes:
    """Histograms of matched stems' horizontal position error and DBH error, before and after.

    Parameters
    ----------
    histograms : :func:`forestslam.report.metrics.error_histograms` (edges in m, counts per bin).
    stats : {"before": {...}, "after": {...}} as ``accuracy.stems.before`` / ``after`` in report.json
        (position_m.rmse, dbh.rmse_m, dbh.bias_m, matched_detected), for the legends; "before" may be None.
    gate_m : the matching gate.
    """
    fig = new_figure(10.0, 4.2)
    ax_p, ax_d = fig.subplots(1, 2)
    pos_edges = 100 * np.asarray(histograms["position_error_edges_m"])
    dbh_edges = 100 * np.asarray(histograms["dbh_error_edges_m"])
    for name, colour in (("before", BEFORE_COLOUR), ("after", AFTER_COLOUR)):
        st = stats.get(name)
        if st is None or histograms[f"position_error_{name}"] is None:
            continue
        rmse, dbh_rmse, dbh_bias = (st["position_m"]["rmse"], st["dbh"]["rmse_m"], st["dbh"]["bias_m"])

        def cm(v, fmt):
            return format(100 * v, fmt) if v is not None else "n/a"

        # hist() of the bin starts weighted by the counts: the stored counts, drawn as step outlines.
        ax_p.hist(
            pos_edges[:-1],
            bins=pos_edges,
            weights=histograms[f"position_error_{name}"],
            histtype="step",
            lw=2,
            color=colour,
            label=f"{name}: {st['matched_detected']} stems, RMSE {cm(rmse, '.1f')} cm",
        )
        ax_d.hist(
            dbh_edges[:-1],
            bins=dbh_edges,
            weights=histograms[f"dbh_error_{name}"],
            histtype="step",
            lw=2,
            color=colour,
            label=f"{name}: RMSE {cm(dbh_rmse, '.1f')} cm, bias {cm(dbh_bias, '+.1f')} cm",
        )
    ax_p.set_xlabel("horizontal position error of matched stems (cm)")
    ax_p.set_title(f"Stem position error (pairs within the {100 * gate_m:g} cm gate)")
    ax_d.set_xlabel("DBH error, detected − reference (cm)")
    n_out = histograms.get("dbh_errors_beyond_edges", 0)
    ax_d.set_title("DBH error" + (f" ({n_out} beyond ±{dbh_edges[-1]:g} cm in the end bins)" if n_out else ""))
    ax_d.axvline(0, color="0.6", lw=0.8)
    for ax in (ax_p, ax_d):
        ax.set_ylabel("stems")
        ax.set_ylim(bottom=0)
        lo, hi = ax.get_ylim()
        ax.set_ylim(0, hi * 1.2)  # room for the legend
        ax.legend(fontsize=8.5, loc="upper right")
        ax.grid(True, color="0.92")
        ax.yaxis.get_major_locator().set_params(integer=True)
    return png_bytes(fig)
