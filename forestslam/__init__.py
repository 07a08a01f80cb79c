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

from importlib import import_module
from typing import TYPE_CHECKING, Any

# The API's names load on first use, so `forestslam --help`, or a Ctrl-C in the first second of a
# command, does not wait for numpy, scipy and GTSAM to load.
_HOMES = {
    "correct": ".api",
    "detect_stems": ".api",
    "Config": ".config",
    "load_config": ".config",
    "ForestSlamError": ".errors",
    "Trajectory": ".geometry.pose",
    "CorrectionResult": ".pipeline",
    "CorrectionSummary": ".pipeline",
    "AccuracyReport": ".report",
    "accuracy_report": ".report",
}

if TYPE_CHECKING:
    from .api import correct, detect_stems
    from .config import Config, load_config
    from .errors import ForestSlamError
    from .geometry.pose import Trajectory
    from .pipeline import CorrectionResult, CorrectionSummary
    from .report import AccuracyReport, accuracy_report


def __getattr__(name: str) -> Any:
    if name not in _HOMES:
        raise AttributeError(f"module 'forestslam' has no attribute {name!r}")
    value = getattr(import_module(_HOMES[name], __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_HOMES])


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
