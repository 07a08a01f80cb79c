"""The stem map: reference stems, and each matched stem's position error before → after, exaggerated."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .canvas import AFTER_COLOUR, BEFORE_COLOUR, TRUTH_COLOUR, new_figure, png_bytes

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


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
    fig = new_figure(8.5, 9.0)
    ax = fig.add_subplot()
    if trajectory_xy_m is not None and len(trajectory_xy_m):
        ax.plot(*trajectory_xy_m.T, color="0.75", lw=1.0, zorder=1, label="trajectory (input)")
    with_reference = reference_xy_m is not None and len(reference_xy_m) > 0
    if with_reference:
        # The reference's diameters and the after match come with the reference.
        assert reference_xy_m is not None and reference_dbh_m is not None and reference_of_after is not None
        big = _draw_reference_stems(ax, reference_xy_m, reference_dbh_m, detection_limit_m)
        before = _exaggerated(reference_xy_m, detected_before_xy_m, reference_of_before, arrow_scale)
        after = _exaggerated(reference_xy_m, detected_after_xy_m, reference_of_after, arrow_scale)
        _draw_errors(ax, reference_xy_m, before, after, arrow_scale)
        missed_before = (
            reference_xy_m[~np.all(np.isfinite(before), axis=1) & big]
            if detected_before_xy_m is not None
            else np.empty((0, 2))
        )
        _draw_unmatched(
            ax,
            reference_xy_m[~np.all(np.isfinite(after), axis=1) & big],
            _unmatched(detected_before_xy_m, reference_of_before),
            _unmatched(detected_after_xy_m, reference_of_after),
            missed_before,
        )
        # Zoom on the stems; the trajectory beyond is only orientation.
        _zoom(ax, np.concatenate([reference_xy_m, before[np.isfinite(before[:, 0])], after[np.isfinite(after[:, 0])]]))
    else:
        _draw_shifts(ax, detected_before_xy_m, detected_after_xy_m, arrow_scale)
        if len(detected_after_xy_m):
            _zoom(ax, detected_after_xy_m)
    _lay_out(fig, ax, origin_xy_m, arrow_scale, with_reference, detected_before_xy_m is not None)
    return png_bytes(fig)


def _draw_reference_stems(ax, reference_xy_m: F64, reference_dbh_m: F64, detection_limit_m: float) -> NDArray[np.bool_]:
    """Circles sized by DBH, grey below the detection limit; returns which stems are at or above it."""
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
    return big


def _exaggerated(reference_xy_m: F64, detected_xy_m: F64 | None, reference_of: I64 | None, k: float) -> F64:
    """(k_ref, 2) where each reference stem's matched detection is drawn: reference + k × error; NaN unmatched."""
    shown = np.full((len(reference_xy_m), 2), np.nan)
    if detected_xy_m is not None and reference_of is not None:
        m = reference_of >= 0
        r = reference_of[m]
        shown[r] = reference_xy_m[r] + k * (detected_xy_m[m] - reference_xy_m[r])
    return shown


def _draw_errors(ax, reference_xy_m: F64, before: F64, after: F64, k: float) -> None:
    """An arrow before → after for each stem matched both times, a line for one matched once, the dots."""
    both = np.all(np.isfinite(before), axis=1) & np.all(np.isfinite(after), axis=1)
    for i in np.flatnonzero(both):
        ax.annotate(
            "",
            xy=after[i],
            xytext=before[i],
            zorder=3,
            arrowprops=dict(arrowstyle="-|>", color="0.25", lw=0.9, shrinkA=2, shrinkB=2, mutation_scale=9),
        )
    # A stem matched only before or only after: a thin line from its reference shows whose it is.
    for shown in (before, after):
        alone = np.all(np.isfinite(shown), axis=1) & ~both
        for i in np.flatnonzero(alone):
            ax.plot(*np.column_stack([reference_xy_m[i], shown[i]]), color="0.55", lw=0.7, zorder=3)
    if np.any(np.isfinite(before[:, 0])):
        ax.scatter(*before.T, s=16, color=BEFORE_COLOUR, zorder=4, label=f"before correction (error ×{k:g})")
    ax.scatter(*after.T, s=16, color=AFTER_COLOUR, zorder=5, label=f"after correction (error ×{k:g})")


def _draw_unmatched(
    ax, missed_xy_m: F64, commission_before_xy_m: F64, commission_after_xy_m: F64, missed_before_xy_m: F64
) -> None:
    """Reference stems not found before, or after, the correction; stems detected with no reference stem
    in the gate."""
    if len(missed_before_xy_m):
        ax.scatter(
            *missed_before_xy_m.T,
            s=150,
            marker="o",
            facecolors="none",
            edgecolors=BEFORE_COLOUR,
            linestyle="--",
            lw=1.2,
            zorder=3,
            label="reference stem not found before correction",
        )
    if len(missed_xy_m):
        ax.scatter(
            *missed_xy_m.T,
            s=90,
            marker="s",
            facecolors="none",
            edgecolors="#c0392b",
            lw=1.2,
            zorder=3,
            label="reference stem not found after correction",
        )
    if len(commission_before_xy_m):
        ax.scatter(
            *commission_before_xy_m.T,
            s=30,
            marker="x",
            color=BEFORE_COLOUR,
            lw=1.2,
            zorder=4,
            label="detected before, no reference stem in the gate (commission)",
        )
    if len(commission_after_xy_m):
        ax.scatter(
            *commission_after_xy_m.T,
            s=40,
            marker="x",
            color="#c0392b",
            lw=1.4,
            zorder=5,
            label="detected after, no reference stem in the gate (commission)",
        )


def _unmatched(detected_xy_m: F64 | None, reference_of: I64 | None) -> F64:
    """(m, 2) the detected stems matched to no reference stem; none without detections."""
    if detected_xy_m is None or reference_of is None:
        return np.empty((0, 2))
    return detected_xy_m[reference_of < 0]


def _draw_shifts(ax, detected_before_xy_m: F64 | None, detected_after_xy_m: F64, k: float) -> None:
    """Without a reference: each corrected stem, and an arrow from where its nearest input stem was."""
    ax.scatter(*detected_after_xy_m.T, s=18, color=AFTER_COLOUR, zorder=5, label="stem after correction")
    if detected_before_xy_m is None or not len(detected_before_xy_m) or not len(detected_after_xy_m):
        return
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
    ax.scatter(*start.T, s=16, color=BEFORE_COLOUR, zorder=4, label=f"nearest stem before correction (offset ×{k:g})")


def _zoom(ax, xy_m: F64) -> None:
    """Limits 3 m around the points."""
    lo, hi = xy_m.min(axis=0) - 3.0, xy_m.max(axis=0) + 3.0
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])


def _lay_out(fig, ax, origin_xy_m: F64, k: float, with_reference: bool, with_before: bool) -> None:
    """Square metres, a page fitted to the map, axis labels, the title with its scale, the legend below."""
    # The limits are fixed around the stems; the box adapts to keep metres square, the page to the box
    # (room for the title above and the legend below).
    ax.set_aspect("equal", adjustable="box")
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    fig.set_size_inches(8.5, float(np.clip(7.2 * (y1 - y0) / max(x1 - x0, 1e-9) + 2.6, 5.0, 13.0)))
    ax.set_xlabel(f"easting − {origin_xy_m[0]:.0f} m")
    ax.set_ylabel(f"northing − {origin_xy_m[1]:.0f} m")
    what = "position error" if with_reference else "shift"
    when = "before → after" if with_before else "after"
    ax.set_title(
        f"Stem map: each stem's {what} {when} the correction, drawn ×{k:g}\n"
        f"(1 m on the map = {100 / k:.3g} cm of {what})"
    )
    ax.grid(True, color="0.92", zorder=0)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.07), ncols=2, fontsize=8.5, frameon=False)
