"""forestslam: correct forest MLS trajectories with stems as Graph-SLAM landmarks.

The public API, one function per job:

>>> import forestslam
>>> stems = forestslam.detect_stems("survey.laz")                                # doctest: +SKIP
>>> result = forestslam.correct("survey.laz", "trajectory.csv", "out/")         # doctest: +SKIP
>>> print("\n".join(result.summary().lines("survey.laz", "out/")))              # doctest: +SKIP
>>> checked = forestslam.correct("survey.laz", "trajectory.csv", "out2/",
...                              reference="reference_stems.csv")                # doctest: +SKIP
>>> checked.accuracy.summary_lines()                                             # doctest: +SKIP
>>> forestslam.load_config("configs/default.toml").graph.gnss_rate_hz            # doctest: +SKIP
>>> forestslam.accuracy_report("out/", reference="reference_stems.csv").to_dict()  # doctest: +SKIP
"""

__version__ = "0.1.0"

from .api import correct, detect_stems
from .config import Config, load_config
from .errors import ForestSlamError
from .geometry.pose import Trajectory
from .pipeline import CorrectionResult, CorrectionSummary
from .report import AccuracyReport, accuracy_report

__all__ = [
    "AccuracyReport",
    "Config",
    "CorrectionResult",
    "CorrectionSummary",
    "ForestSlamError",
    "Trajectory",
    "accuracy_report",
    "correct",
    "detect_stems",
    "load_config",
]
