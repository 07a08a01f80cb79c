"""Shared fixtures: the shipped sample scene cut down to test size, and surveys simulated from it.

Five test files used to carry their own copy of "the sample scene, shrunk". The copies are not one scene:
each was sized for what its tests measure (the correction's 24 x 22 m plot, the report's 50 Hz poses, the
batch's one-minute survey ...), so each is kept here under its own name in ``SAMPLE_VARIANTS``; changing
one changes only the tests that ask for it.

``shrunk_sample(name)``
    the :class:`~forestslam.simulate.Scene` (a frozen value; cheap).
``simulated(name, seed)``
    its :class:`~forestslam.simulate.SimulatedSurvey`, simulated once per session. Shared: never modify it.
``saved_survey(name, seed)``
    a folder holding its ``SURVEY_FILES``, written once per session under ``tmp_path_factory``. Read-only:
    outputs go to another folder, and a test that changes an input copies the folder first.
``report_run``
    (survey folder, output folder): the "report" survey corrected through the CLI with its reference and
    truth, so with the accuracy report (test_report, test_report_page). Read-only: copy it to change it.

Under pytest-xdist each worker process has its own session, so a survey two workers need is simulated
twice; within one worker it is simulated once however many files ask for it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable

import pytest

from forestslam.simulate import Scene, SimulatedSurvey, load_scene, save_survey, simulate_survey

# name -> {scene field: value, or section: {field: value}} applied to load_scene("sample").
SAMPLE_VARIANTS: dict[str, dict] = {
    # End-to-end correction (test_correction): two lanes over 24 x 22 m with the sample's own scanner.
    "small": dict(name="small", plot=dict(size_x_m=24.0, size_y_m=22.0), platform=dict(road_length_m=6.0)),
    # The same plot cut to 8 m deep and driven once (test_correction): no stem is seen on two passes.
    "small_one_lane": dict(
        name="small", plot=dict(size_x_m=24.0, size_y_m=8.0), platform=dict(road_length_m=6.0, lane_count=1)
    ),
    # The simulator's physics (test_simulate): 22 x 18 m, 0.75° beams to 25 m; seconds to simulate.
    "tiny": dict(
        name="tiny",
        plot=dict(size_x_m=22.0, size_y_m=18.0),
        scanner=dict(angular_step_deg=0.75, max_range_m=25.0),
        platform=dict(road_length_m=6.0),
    ),
    # A drifted survey for the front-end's observations (test_observations): 22 x 18 m, the sample's scanner
    # and name.
    "observations": dict(plot=dict(size_x_m=22.0, size_y_m=18.0), platform=dict(road_length_m=6.0)),
    # Accuracy reports (test_report): 20 x 18 m, two lanes, 1° beams, 50 Hz poses (~15 s to correct).
    "report": dict(
        name="tiny_report",
        plot=dict(size_x_m=20.0, size_y_m=18.0),
        platform=dict(road_length_m=4.0, rate_hz=50.0),
        scanner=dict(angular_step_deg=1.0),
    ),
    # Batch campaigns (test_batch): the smallest, a ~60 s survey of a few trees seen on both lanes.
    "batch": dict(
        name="tiny",
        plot=dict(size_x_m=10.0, size_y_m=14.0),
        platform=dict(road_length_m=2.0, rate_hz=50.0),
        scanner=dict(max_range_m=15.0, angular_step_deg=1.0),
    ),
}


def shrink(scene: Scene, changes: dict) -> Scene:
    """``scene`` with ``changes``: a dict value replaces fields of that section, anything else the field."""
    return dataclasses.replace(
        scene,
        **{
            key: dataclasses.replace(getattr(scene, key), **value) if isinstance(value, dict) else value
            for key, value in changes.items()
        },
    )


@pytest.fixture(scope="session")
def sample_scene() -> Scene:
    """The shipped sample scene (configs/scenes/sample.toml), unchanged."""
    return load_scene("sample")


@pytest.fixture(scope="session")
def shrunk_sample(sample_scene) -> Callable[[str], Scene]:
    """``shrunk_sample(name)``: the sample scene as ``SAMPLE_VARIANTS[name]`` cuts it down."""

    def make(name: str) -> Scene:
        return shrink(sample_scene, SAMPLE_VARIANTS[name])

    return make


@pytest.fixture(scope="session")
def simulated(shrunk_sample) -> Callable[[str, int], SimulatedSurvey]:
    """``simulated(name, seed)``: the survey of ``shrunk_sample(name)``, simulated once per session."""
    cache: dict[tuple[str, int], SimulatedSurvey] = {}

    def get(name: str, seed: int) -> SimulatedSurvey:
        if (name, seed) not in cache:
            cache[name, seed] = simulate_survey(shrunk_sample(name), seed=seed)
        return cache[name, seed]

    return get


@pytest.fixture(scope="session")
def saved_survey(simulated, tmp_path_factory) -> Callable[[str, int], Path]:
    """``saved_survey(name, seed)``: a read-only folder with ``simulated(name, seed)``'s files, written once."""
    folders: dict[tuple[str, int], Path] = {}

    def get(name: str, seed: int) -> Path:
        if (name, seed) not in folders:
            folder = tmp_path_factory.mktemp(f"survey_{name}_seed{seed}")
            save_survey(folder, simulated(name, seed))
            folders[name, seed] = folder
        return folders[name, seed]

    return get


@pytest.fixture(scope="session")
def report_run(saved_survey, tmp_path_factory) -> tuple[Path, Path]:
    """(survey folder, output folder) of ``saved_survey("report", 7)`` corrected with a reference and a truth."""
    from forestslam.cli import main

    root = saved_survey("report", 7)
    out = tmp_path_factory.mktemp("report") / "out"
    code = main(
        [
            "correct",
            str(root / "survey.laz"),
            "--trajectory",
            str(root / "trajectory.csv"),
            "--out",
            str(out),
            "--reference",
            str(root / "reference_stems.csv"),
            "--truth-trajectory",
            str(root / "truth_trajectory.csv"),
        ]
    )
    assert code == 0
    return root, out


SMALL_SCENE_TOML = """
name = "small"
[plot]
size_x_m = 12.0
size_y_m = 10.0
[platform]
lane_count = 2
road_length_m = 3.0
rate_hz = 50.0
[scanner]
angular_step_deg = 1.5
max_range_m = 15.0
"""


@pytest.fixture(scope="session")
def small_scene_file(tmp_path_factory) -> Path:
    """A 12 × 10 m two-lane scene TOML that `forestslam simulate` runs in seconds (for CLI subprocesses)."""
    path = tmp_path_factory.mktemp("small_scene") / "scene.toml"
    path.write_text(SMALL_SCENE_TOML)
    return path
