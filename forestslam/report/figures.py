"""The report's figures, each a function of arrays returning PNG bytes (nothing is written to disk).

2D figures use matplotlib's object API on an Agg canvas (no pyplot state, no display needed). The 3D
view uses pyvista off screen in a child process: VTK without a display or OSMesa/EGL can abort the
process outright, which no ``except`` would catch, so the child takes that risk and the report
carries a warning instead (:class:`RenderUnavailable`).
"""

from __future__ import annotations

import io
import subprocess
import sys

import numpy as np
from numpy.typing import NDArray

from ..frontend.passes import ExampleStem

F64 = NDArray[np.float64]

BEFORE_COLOUR = "#d95f02"  # orange: the input (uncorrected)
AFTER_COLOUR = "#1b6ac9"  # blue: corrected
TRUTH_COLOUR = "black"
DPI = 110
RENDER_TIMEOUT_S = 180.0


class RenderUnavailable(RuntimeError):
    """The 3D view could not be rendered on this machine (the message says why, in plain words)."""


def _figure(width_in: float, height_in: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")


def _png(fig) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI)
    return buffer.getvalue()


# --- stem map ------------------------------------------------------------------------------------------
def stem_map_png(
    *,
    reference_xy_m: F64 | None,
    reference_dbh_m: F64 | None,
    detected_before_xy_m: F64 | None,
    reference_of_before: NDArray[np.int64] | None,
    detected_after_xy_m: F64,
    reference_of_after: NDArray[np.int64] | None,
    trajectory_xy_m: F64 | None,
    arrow_scale: float,
    detection_limit_m: float,
    origin_xy_m: F64,
) -> bytes:
    """Stem map: reference stems, and each matched stem's position error before → after, exaggerated.

    Around every reference stem the detected positions are drawn at ``reference + arrow_scale ×
    (detected − reference)``, an arrow from the one before the correction to the one after; an
    arrow pointing into its reference circle is an improvement. Without a reference, arrows run from
    the corrected stems' positions to where the nearest uncorrected stem was, scaled the same way.

    Parameters
    ----------
    reference_xy_m, reference_dbh_m : (k, 2), (k,) reference stems, local metres (None without).
    detected_before_xy_m, detected_after_xy_m : (n, 2) stems of the input and of the corrected cloud.
    reference_of_before, reference_of_after : (n,) matched reference row of each detected stem, −1 unmatched.
    trajectory_xy_m : (t, 2) the input trajectory, thinned, for orientation.
    arrow_scale : exaggeration of the errors.
    detection_limit_m : reference stems thinner than this are drawn grey.
    origin_xy_m : (2,) world coordinates of the local origin, for the axis labels.
    """
    fig = _figure(8.5, 9.0)
    ax = fig.add_subplot()
    if trajectory_xy_m is not None and len(trajectory_xy_m):
        ax.plot(*trajectory_xy_m.T, color="0.75", lw=1.0, zorder=1, label="trajectory (input)")
    k = arrow_scale
    if reference_xy_m is not None and len(reference_xy_m):
        # The reference's diameters and the after match come with the reference.
        assert reference_dbh_m is not None and reference_of_after is not None
        size = 12 + 400 * np.clip(reference_dbh_m, 0.0, 0.8)
        big = reference_dbh_m >= detection_limit_m
        ax.scatter(
            *reference_xy_m[big].T,
            s=size[big],
            facecolors="none",
            edgecolors=TRUTH_COLOUR,
            lw=1.1,
            zorder=2,
            label="reference stem (marker size ∝ DBH)",
        )
        if np.any(~big):
            ax.scatter(
                *reference_xy_m[~big].T,
                s=size[~big],
                facecolors="none",
                edgecolors="0.6",
                lw=0.8,
                zorder=2,
                label=f"reference stem below {100 * detection_limit_m:g} cm DBH",
            )
        shown_b = np.full((len(reference_xy_m), 2), np.nan)
        shown_a = np.full((len(reference_xy_m), 2), np.nan)
        if detected_before_xy_m is not None and reference_of_before is not None:
            m = reference_of_before >= 0
            r = reference_of_before[m]
            shown_b[r] = reference_xy_m[r] + k * (detected_before_xy_m[m] - reference_xy_m[r])
        m = reference_of_after >= 0
        r = reference_of_after[m]
        shown_a[r] = reference_xy_m[r] + k * (detected_after_xy_m[m] - reference_xy_m[r])
        both = np.all(np.isfinite(shown_b), axis=1) & np.all(np.isfinite(shown_a), axis=1)
        for i in np.flatnonzero(both):
            ax.annotate(
                "",
                xy=shown_a[i],
                xytext=shown_b[i],
                zorder=3,
                arrowprops=dict(arrowstyle="-|>", color="0.25", lw=0.9, shrinkA=2, shrinkB=2, mutation_scale=9),
            )
        # A stem matched only before or only after: a thin line from its reference shows whose it is.
        for shown in (shown_b, shown_a):
            alone = np.all(np.isfinite(shown), axis=1) & ~both
            for i in np.flatnonzero(alone):
                ax.plot(*np.column_stack([reference_xy_m[i], shown[i]]), color="0.55", lw=0.7, zorder=3)
        if np.any(np.isfinite(shown_b[:, 0])):
            ax.scatter(*shown_b.T, s=16, color=BEFORE_COLOUR, zorder=4, label=f"before correction (error ×{k:g})")
        ax.scatter(*shown_a.T, s=16, color=AFTER_COLOUR, zorder=5, label=f"after correction (error ×{k:g})")
        missed = ~np.all(np.isfinite(shown_a), axis=1) & big
        if np.any(missed):
            ax.scatter(
                *reference_xy_m[missed].T,
                s=90,
                marker="s",
                facecolors="none",
                edgecolors="#c0392b",
                lw=1.2,
                zorder=3,
                label="reference stem not found after correction",
            )
        if detected_before_xy_m is not None and reference_of_before is not None and np.any(reference_of_before < 0):
            ax.scatter(
                *detected_before_xy_m[reference_of_before < 0].T,
                s=30,
                marker="x",
                color=BEFORE_COLOUR,
                lw=1.2,
                zorder=4,
                label="detected before, no reference stem in the gate (commission)",
            )
        extra = reference_of_after < 0
        if np.any(extra):
            ax.scatter(
                *detected_after_xy_m[extra].T,
                s=40,
                marker="x",
                color="#c0392b",
                lw=1.4,
                zorder=5,
                label="detected after, no reference stem in the gate (commission)",
            )
        # Zoom on the stems; the trajectory beyond is only orientation.
        drawn = [reference_xy_m, shown_b[np.isfinite(shown_b[:, 0])], shown_a[np.isfinite(shown_a[:, 0])]]
        shown = np.concatenate(drawn)
        lo, hi = shown.min(axis=0) - 3.0, shown.max(axis=0) + 3.0
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    else:
        ax.scatter(*detected_after_xy_m.T, s=18, color=AFTER_COLOUR, zorder=5, label="stem after correction")
        if detected_before_xy_m is not None and len(detected_before_xy_m) and len(detected_after_xy_m):
            from scipy.spatial import cKDTree

            d, j = cKDTree(detected_before_xy_m).query(detected_after_xy_m, distance_upper_bound=1.0)
            ok = np.isfinite(d)
            start = detected_after_xy_m[ok] + k * (detected_before_xy_m[j[ok]] - detected_after_xy_m[ok])
            for a, b in zip(start, detected_after_xy_m[ok]):
                ax.annotate(
                    "",
                    xy=b,
                    xytext=a,
                    zorder=3,
                    arrowprops=dict(arrowstyle="-|>", color="0.25", lw=0.9, mutation_scale=9),
                )
            ax.scatter(
                *start.T, s=16, color=BEFORE_COLOUR, zorder=4, label=f"nearest stem before correction (offset ×{k:g})"
            )
        if len(detected_after_xy_m):
            lo, hi = detected_after_xy_m.min(axis=0) - 3.0, detected_after_xy_m.max(axis=0) + 3.0
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
    # The limits are fixed around the stems; the box adapts to keep metres square, the page to the box
    # (room for the title above and the legend below).
    ax.set_aspect("equal", adjustable="box")
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    fig.set_size_inches(8.5, float(np.clip(7.2 * (y1 - y0) / max(x1 - x0, 1e-9) + 2.6, 5.0, 13.0)))
    ax.set_xlabel(f"easting − {origin_xy_m[0]:.0f} m")
    ax.set_ylabel(f"northing − {origin_xy_m[1]:.0f} m")
    what = "position error" if reference_xy_m is not None and len(reference_xy_m) else "shift"
    when = "before → after" if detected_before_xy_m is not None else "after"
    ax.set_title(
        f"Stem map: each stem's {what} {when} the correction, drawn ×{k:g}\n"
        f"(1 m on the map = {100 / k:.3g} cm of {what})"
    )
    ax.grid(True, color="0.92", zorder=0)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.07), ncols=2, fontsize=8.5, frameon=False)
    return _png(fig)


# --- histograms ----------------------------------------------------------------------------------------
def error_histograms_png(histograms: dict, stats: dict, gate_m: float) -> bytes:
    """Histograms of matched stems' horizontal position error and DBH error, before and after.

    Parameters
    ----------
    histograms : :func:`forestslam.report.metrics.error_histograms` (edges in m, counts per bin).
    stats : {"before": {...}, "after": {...}} as ``accuracy.stems.before`` / ``after`` in report.json
        (position_m.rmse, dbh.rmse_m, dbh.bias_m, matched_detected), for the legends; "before" may be None.
    gate_m : the matching gate.
    """
    fig = _figure(10.0, 4.2)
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
    return _png(fig)


# --- time series ---------------------------------------------------------------------------------------
def _shade(ax, time_s: F64, mask: NDArray[np.bool_] | None, label: str | None) -> None:
    if mask is None or not np.any(mask):
        return
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    starts, ends = np.flatnonzero(np.diff(m) == 1), np.flatnonzero(np.diff(m) == -1) - 1
    for n, (a, b) in enumerate(zip(starts, ends)):
        ax.axvspan(time_s[a], time_s[b], color="#2ca02c", alpha=0.08, lw=0, label=label if n == 0 else None)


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
    fig = _figure(10.0, 7.0)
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
    return _png(fig)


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
    fig = _figure(10.0, 7.0)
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
    return _png(fig)


# --- double stems --------------------------------------------------------------------------------------
def slice_examples_png(examples: tuple[ExampleStem, ...] | list[ExampleStem]) -> bytes:
    """DBH-slice points of a few stems seen on several passes, before and after, coloured by pass.

    Before the correction a drifting trajectory leaves one arc per pass, offset from each other
    (a "double stem"); after it the arcs should lie on one circle.
    """
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    n = len(examples)
    fig = _figure(11.0, 4.4 * n)
    axes = np.atleast_2d(fig.subplots(n, 2, squeeze=False))
    theta = np.linspace(0, 2 * np.pi, 181)
    for row, ex in zip(axes, examples):
        pts = np.concatenate([ex.before_xyz_m[:, :2], ex.after_xyz_m[:, :2]])
        half = max(float(np.max(np.abs(pts))) if len(pts) else 0.0, 1.6 * ex.radius_m) * 1.08
        for ax, xyz, centres, when in (
            (row[0], ex.before_xyz_m, ex.pass_centres_before_m, "before"),
            (row[1], ex.after_xyz_m, ex.pass_centres_after_m, "after"),
        ):
            for p in range(len(ex.pass_start_s)):
                m = ex.pass_of_point == p
                ax.scatter(
                    *(100 * xyz[m, :2]).T,
                    s=9,
                    lw=0,
                    color=cmap(p % 10),
                    label=f"pass {p + 1} (t = {ex.pass_start_s[p]:.0f} s)",
                )
                ax.plot(*(100 * centres[p]), marker="+", ms=11, mew=2, color=cmap(p % 10))
            if when == "before":
                for x, y, r in ex.before_circles:
                    ax.plot(100 * (x + r * np.cos(theta)), 100 * (y + r * np.sin(theta)), "--", color="0.2", lw=1)
                ax.plot(
                    [], [], "--", color="0.2", lw=1, label=f"stems found in the input cloud ({len(ex.before_circles)})"
                )
                offset = ex.offset_before_m
            else:
                ax.plot(
                    100 * ex.radius_m * np.cos(theta),
                    100 * ex.radius_m * np.sin(theta),
                    "-",
                    color="0.2",
                    lw=1.2,
                    label=f"stem after (DBH {200 * ex.radius_m:.1f} cm)",
                )
                offset = ex.offset_after_m
            ax.plot([], [], "+", color="0.3", ms=9, mew=2, label="circle centre of each pass")
            ax.set_title(
                f"Stem {ex.stem_id}, {when} the correction:\npass centres up to {100 * offset:.1f} cm apart",
                fontsize=10,
            )
            ax.set_xlim(-100 * half, 100 * half)
            ax.set_ylim(-100 * half, 100 * half)
            ax.set_aspect("equal")
            ax.set_xlabel("east of the corrected stem centre (cm)")
            ax.set_ylabel("north (cm)")
            ax.grid(True, color="0.92")
        # One legend per row, beside it: the passes are the same in both panels, and no point is hidden.
        handles: dict = {}
        for ax in row:
            for h, label in zip(*ax.get_legend_handles_labels()):
                handles.setdefault(label, h)
        row[1].legend(
            handles.values(),
            handles.keys(),
            fontsize=8,
            loc="upper left",
            bbox_to_anchor=(1.03, 1.0),
            markerscale=1.5,
            frameon=False,
        )
    fig.suptitle("Breast-height slice of the stems seen on several passes: a double stem becomes one circle")
    return _png(fig)


# --- 3D ------------------------------------------------------------------------------------------------
def slice_3d_png(before_xyz_m: F64, after_xyz_m: F64, time_s: F64, *, timeout_s: float = RENDER_TIMEOUT_S) -> bytes:
    """3D view of a DBH slice before and after the correction, coloured by time (one colour per pass).

    Rendered with pyvista off screen in a child process (see the module docstring).

    Parameters
    ----------
    before_xyz_m, after_xyz_m : (n, 3) the same points before and after, metres.
    time_s : (n,) their times from the survey start, seconds.

    Raises
    ------
    RenderUnavailable
        When pyvista is missing or cannot render here (no display, no OSMesa/EGL); the message says why.
    """
    if len(after_xyz_m) == 0:
        raise RenderUnavailable("there are no slice points to show")
    centre = np.median(after_xyz_m, axis=0)
    payload = io.BytesIO()
    np.savez(
        payload,
        before=(before_xyz_m - centre).astype(np.float32),
        after=(after_xyz_m - centre).astype(np.float32),
        time=np.asarray(time_s, dtype=np.float32),
    )
    try:
        done = subprocess.run(
            [sys.executable, "-m", "forestslam.report.render3d"],
            input=payload.getvalue(),
            capture_output=True,
            timeout=timeout_s,
            check=False,
        )
    except subprocess.TimeoutExpired:
        raise RenderUnavailable(f"pyvista did not finish rendering within {timeout_s:.0f} s") from None
    except OSError as exc:
        raise RenderUnavailable(f"could not start the renderer: {exc.strerror or exc}") from None
    if done.returncode != 0 or not done.stdout.startswith(b"\x89PNG"):
        lines = [ln.strip() for ln in done.stderr.decode("utf-8", "replace").splitlines() if ln.strip()]
        reason = next((ln for ln in reversed(lines) if "Error" in ln or "error" in ln), lines[-1] if lines else "")
        how = f"exit code {done.returncode}" if done.returncode >= 0 else f"killed by signal {-done.returncode}"
        raise RenderUnavailable(
            f"pyvista could not render off screen on this machine ({how}"
            f"{': ' + reason[:200] if reason else ''}); this usually means no display and "
            "no OSMesa or EGL library"
        )
    return done.stdout
