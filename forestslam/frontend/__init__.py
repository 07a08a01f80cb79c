"""The front-end: from the cloud to what the graph sees.

ground (the streamed DTM and height above ground; :mod:`.ground_surface` its robust surface fits) and
slices (bands of points above it) → stems (circles at breast height; :mod:`.column`: the stems it
misses, on the stem column, from the layer circles of :mod:`.column_layers`) → observations (one circle
per pass and band over each stem, fitted in :mod:`.pass_circles`), their quality flags in
:mod:`.quality`; :mod:`.run` streams a cloud through them, :mod:`.refit` finds the stems in the
corrected cloud, :mod:`.passes` measures double stems before and after a correction.
"""

from .run import FrontEnd, detect_stems, run_frontend, run_frontend_points

__all__ = ["FrontEnd", "detect_stems", "run_frontend", "run_frontend_points"]
