"""The report's figures, each a function of arrays returning PNG bytes (nothing is written to disk).

2D figures use matplotlib's object API on an Agg canvas (no pyplot state, no display needed). The 3D
view uses pyvista off screen in a child process: VTK without a display or OSMesa/EGL can abort the
process outright, which no ``except`` would catch, so the child takes that risk and the report
carries a warning instead (:class:`RenderUnavailable`).

Modules: ``stem_map``, ``histograms`` (stem errors), ``series`` (the trajectory over time), ``slices``
(double stems in 2D, and the 3D view), ``canvas`` (figure and PNG, the colours).
"""

from .canvas import AFTER_COLOUR, BEFORE_COLOUR, TRUTH_COLOUR
from .histograms import error_histograms_png
from .series import correction_png, trajectory_error_png
from .slices import RENDER_TIMEOUT_S, RenderUnavailable, passes_of_points, slice_3d_png, slice_examples_png
from .stem_map import stem_map_png

__all__ = [
    "AFTER_COLOUR",
    "BEFORE_COLOUR",
    "RENDER_TIMEOUT_S",
    "TRUTH_COLOUR",
    "RenderUnavailable",
    "correction_png",
    "error_histograms_png",
    "passes_of_points",
    "slice_3d_png",
    "slice_examples_png",
    "stem_map_png",
    "trajectory_error_png",
]
