"""The figures' canvas: matplotlib's object API on an Agg canvas, no pyplot state, no display needed."""

from __future__ import annotations

import io

BEFORE_COLOUR = "#d95f02"  # orange: the input (uncorrected)
AFTER_COLOUR = "#1b6ac9"  # blue: corrected
TRUTH_COLOUR = "black"
DPI = 110


def new_figure(width_in: float, height_in: float):
    """A matplotlib Figure of that size (inches), constrained layout."""
    from matplotlib.figure import Figure

    return Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")


def png_bytes(fig) -> bytes:
    """The figure drawn as PNG."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI)
    return buffer.getvalue()
