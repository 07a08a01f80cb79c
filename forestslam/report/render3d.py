"""Child process of :func:`forestslam.report.figures.slice_3d_png`: npz on stdin → PNG on stdout.

Run as ``python -m forestslam.report.render3d``. Kept apart so that a VTK that cannot open an
off-screen context (and aborts) takes only this process down.
"""

from __future__ import annotations

import io
import sys

import numpy as np

WINDOW_PX = (1400, 640)


def render(
    before_xyz_m: np.ndarray, after_xyz_m: np.ndarray, pass_of_point: np.ndarray, colours: np.ndarray, labels
) -> bytes:
    """Two views side by side, before | after, one colour per pass (``colours`` (p, 3) RGB in 0-1 and
    ``labels`` (p,) of passes 0 … p−1, shown in a legend), with axes in metres."""
    import pyvista as pv

    pv.OFF_SCREEN = True
    try:  # VTK's own log lines (e.g. "bad X server connection") are noise here
        import vtk

        vtk.vtkLogger.SetStderrVerbosity(vtk.vtkLogger.VERBOSITY_OFF)
    except Exception:  # noqa: BLE001 - an older VTK without vtkLogger renders just as well
        pass
    plotter = pv.Plotter(off_screen=True, shape=(1, 2), window_size=list(WINDOW_PX), border=False)
    plotter.set_background("white")
    views = ((before_xyz_m, "before the correction"), (after_xyz_m, "after the correction"))
    for col, (xyz, title) in enumerate(views):
        plotter.subplot(0, col)
        xyz = np.asarray(xyz, dtype=np.float64)
        for p, colour in enumerate(colours):
            mine = pass_of_point == p
            if np.any(mine):
                plotter.add_points(
                    pv.PolyData(xyz[mine]), color=tuple(colour), point_size=4.5, render_points_as_spheres=True
                )
        plotter.add_text(f"DBH slice, {title}", font_size=13, position="upper_left", color="black")
        # A scale: the slice's extent in metres around the first example stem (local coordinates).
        plotter.show_bounds(
            xtitle="x (m)", ytitle="y (m)", ztitle="z (m)", color="black", font_size=10, grid=False, location="outer"
        )
        plotter.add_axes(color="black", line_width=2, labels_off=False)
        # Oblique from the south-south-east, above: the stems stand up, the passes' arcs show side by side.
        plotter.view_vector((0.35, -1.0, 1.2), viewup=(0, 0, 1))
        plotter.reset_camera()
        plotter.camera.zoom(1.2)
    # One legend, beside the corrected slice: the same passes in both views, coloured as in the 2D figure.
    plotter.add_legend(
        [[str(label), tuple(colour), "circle"] for label, colour in zip(labels, colours)],
        bcolor="white",
        loc="upper right",
        size=(0.28, min(0.5, 0.06 * len(labels))),
    )
    plotter.link_views()
    image = plotter.screenshot(return_img=True)
    assert image is not None  # return_img=True
    plotter.close()
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(image).save(out, format="PNG", optimize=True)
    return out.getvalue()


def main() -> int:
    arrays = np.load(io.BytesIO(sys.stdin.buffer.read()))
    png = render(arrays["before"], arrays["after"], arrays["pass_of_point"], arrays["colours"], arrays["labels"])
    sys.stdout.buffer.write(png)
    sys.stdout.buffer.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
