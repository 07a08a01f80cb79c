"""A forest MLS survey simulator with known truth (terrain, stems, trajectory, GNSS-IMU error).

>>> from forestslam.simulate import load_scene, simulate_survey, with_scanner
>>> survey = simulate_survey(load_scene("sample"), seed=7)      # doctest: +SKIP
>>> survey.summary["median_double_stem_offset_m"]                 # doctest: +SKIP
>>> spinning = simulate_survey(with_scanner(load_scene("sample"), "backpack_spinning"), seed=7)  # doctest: +SKIP
"""

from .output import SURVEY_FILES, save_survey
from .real import RESIMULATED_FILES, ResimulatedSurvey, ResimulationParams, resimulate, save_resimulated
from .scene import Scene, load_scene, scanner_names, scene_names, with_scanner
from .survey import SimulatedSurvey, scene_for_duration, simulate_survey, stem_passes, true_terrain

__all__ = [
    "RESIMULATED_FILES",
    "ResimulatedSurvey",
    "ResimulationParams",
    "Scene",
    "SimulatedSurvey",
    "SURVEY_FILES",
    "load_scene",
    "resimulate",
    "save_resimulated",
    "save_survey",
    "scanner_names",
    "scene_for_duration",
    "scene_names",
    "simulate_survey",
    "stem_passes",
    "true_terrain",
    "with_scanner",
]
