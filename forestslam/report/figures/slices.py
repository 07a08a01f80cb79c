"""Breast-height slices of stems seen on several passes, before and after: in 2D, and in 3D off screen.

The 3D view uses pyvista off screen in a child process: VTK without a display or OSMesa/EGL can abort the
process outright, which no ``except`` would catch, so the child takes that risk and the report
carries a warning instead (:class:`RenderUnavailable`).
"""

from __future__ import annotations

import io
import subprocess
import sys

import numpy as np
from numpy.typing import NDArray

from ...frontend.passes import ExampleStem
from .canvas import new_figure, png_bytes

F64 = NDArray[np.float64]

RENDER_TIMEOUT_S = 180.0
_CIRCLE = np.linspace(0, 2 * np.pi, 181)  # angles of a drawn circle


class RenderUnavailable(RuntimeError):
    """The 3D view could not be rendered on this machine (the message says why, in plain words)."""


def slice_examples_png(examples: tuple[ExampleStem, ...] | list[ExampleStem]) -> bytes:
    """DBH-slice points of a few stems seen on several passes, before and after, coloured by pass.

    Before the correction a drifting trajectory leaves one arc per pass, offset from each other
    (a "double stem"); after it the arcs should lie on one circle.
    """
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    n = len(examples)
    fig = new_figure(11.0, 4.4 * n)
    axes = np.atleast_2d(fig.subplots(n, 2, squeeze=False))
    for row, ex in zip(axes, examples):
        pts = np.concatenate([ex.before_xyz_m[:, :2], ex.after_xyz_m[:, :2]])
        half = max(float(np.max(np.abs(pts))) if len(pts) else 0.0, 1.6 * ex.radius_m) * 1.08
        _draw_slice(row[0], ex, "before", half, cmap)
        _draw_slice(row[1], ex, "after", half, cmap)
        _row_legend(row)
    fig.suptitle("Breast-height slice of the stems seen on several passes: a double stem becomes one circle")
    return png_bytes(fig)


def _draw_slice(ax, ex: ExampleStem, when: str, half_m: float, cmap) -> None:
    """One panel: the slice points by pass with each pass's circle centre, and the stems found there."""
    xyz, centres = (
        (ex.before_xyz_m, ex.pass_centres_before_m) if when == "before" else (ex.after_xyz_m, ex.pass_centres_after_m)
    )
    for p in range(len(ex.pass_start_s)):
        m = ex.pass_of_point == p
        ax.scatter(*(100 * xyz[m, :2]).T, s=9, lw=0, color=cmap(p % 10), label=pass_label(ex, p))
        ax.plot(*(100 * centres[p]), marker="+", ms=11, mew=2, color=cmap(p % 10))
    if when == "before":
        for x, y, r in ex.before_circles:
            ax.plot(100 * (x + r * np.cos(_CIRCLE)), 100 * (y + r * np.sin(_CIRCLE)), "--", color="0.2", lw=1)
        ax.plot([], [], "--", color="0.2", lw=1, label=f"stems found in the input cloud ({len(ex.before_circles)})")
        offset = ex.offset_before_m
    else:
        ax.plot(
            100 * ex.radius_m * np.cos(_CIRCLE),
            100 * ex.radius_m * np.sin(_CIRCLE),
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
    ax.set_xlim(-100 * half_m, 100 * half_m)
    ax.set_ylim(-100 * half_m, 100 * half_m)
    ax.set_aspect("equal")
    ax.set_xlabel("east of the corrected stem centre (cm)")
    ax.set_ylabel("north (cm)")
    ax.grid(True, color="0.92")


def pass_colour(p: int) -> tuple[float, float, float]:
    """RGB (0-1) of pass ``p``: matplotlib's tab10, as in :func:`slice_examples_png`."""
    import matplotlib

    r, g, b, _ = matplotlib.colormaps["tab10"](p % 10)
    return float(r), float(g), float(b)


def _row_legend(row) -> None:
    """One legend per row, beside it: the passes are the same in both panels, and no point is hidden."""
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


def pass_label(ex: ExampleStem, p: int) -> str:
    """The legend entry of pass ``p`` of an example stem, in the 2D and the 3D figure alike."""
    return f"pass {p + 1} (t = {ex.pass_start_s[p]:.0f} s)"


def passes_of_points(ex: ExampleStem, time_s: F64) -> tuple[NDArray[np.int64], list[str]]:
    """(n,) the pass of each point of the 3D view: the example stem's pass that starts nearest the
    point's time (the slice around it was scanned on the same passes); and the passes' labels.

    >>> ex = ExampleStem(1, np.zeros(2), 0.1, *[np.zeros((0, 3))] * 2, np.zeros(0, np.int64),
    ...                  *[np.zeros((0, 2))] * 2, np.zeros((0, 3)), np.array([10.0, 70.0]))
    >>> passes, labels = passes_of_points(ex, np.array([8.0, 12.0, 66.0, 75.0]))
    >>> passes.tolist(), labels
    ([0, 0, 1, 1], ['pass 1 (t = 10 s)', 'pass 2 (t = 70 s)'])
    """
    starts = np.asarray(ex.pass_start_s, dtype=np.float64)
    nearest = np.argmin(np.abs(np.asarray(time_s, dtype=np.float64)[:, None] - starts[None, :]), axis=1)
    return nearest.astype(np.int64), [pass_label(ex, p) for p in range(len(starts))]


def slice_3d_png(
    before_xyz_m: F64,
    after_xyz_m: F64,
    pass_of_point: NDArray[np.int64],
    pass_labels: list[str],
    *,
    timeout_s: float = RENDER_TIMEOUT_S,
) -> bytes:
    """3D view of a DBH slice before and after the correction, one colour per pass (the colours of
    :func:`slice_examples_png`, in a legend), with axes in metres.

    Rendered with pyvista off screen in a child process (see the module docstring).

    Parameters
    ----------
    before_xyz_m, after_xyz_m : (n, 3) the same points before and after, metres.
    pass_of_point : (n,) each point's pass, 0 … p−1 (:func:`passes_of_points`).
    pass_labels : (p,) the passes' legend entries.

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
        pass_of_point=np.asarray(pass_of_point, dtype=np.int64),
        colours=np.array([pass_colour(p) for p in range(len(pass_labels))], dtype=np.float64).reshape(-1, 3),
        labels=np.array(pass_labels, dtype=str),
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
