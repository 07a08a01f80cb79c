"""The front-end: from the cloud to what the graph sees.

ground (DTM, height above ground, slices) → stems (circles at breast height, and on the stem column)
→ observations (one circle per pass and band over each stem); :mod:`.run` streams a cloud through
them, :mod:`.passes` measures double stems before and after a correction.
"""

from .run import FrontEnd, detect_stems, run_frontend, run_frontend_points

__all__ = ["FrontEnd", "detect_stems", "run_frontend", "run_frontend_points"]
