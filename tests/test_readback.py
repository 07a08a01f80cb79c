"""corrected.laz read back against its input, chunk by chunk (issue 15.8; laspy issue 352: large direct writes
gave corrupted LAZ files): the point count, every raw field but X, Y, Z byte for byte, xyz finite and inside the
header bounds, and header bounds that are the points' own.

The check is ``check_read_back`` of bench/bench_scale.py, the one implementation: the scale benchmark applies it
to its 30 M-point outputs, these tests to small corrected clouds, one of them written in chunks far smaller than
the cloud. The script is loaded from its file, since bench/ is not a package.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path

import laspy
import numpy as np
import pytest

import forestslam
from forestslam.config import Config

BENCH_SCALE = Path(__file__).resolve().parents[1] / "bench" / "bench_scale.py"
SMALL_CHUNK = 10_000  # the smallest chunk the config accepts


@pytest.fixture(scope="module")
def check_read_back():
    spec = importlib.util.spec_from_file_location("bench_scale", BENCH_SCALE)
    module = importlib.util.module_from_spec(spec)
    # Its dataclasses look their module up in sys.modules while the class is made.
    sys.modules[spec.name] = module
    try:
        spec.loader.exec_module(module)
    finally:
        del sys.modules[spec.name]
    return module.check_read_back


def corrected_cloud(root: Path, out: Path, chunk_points: int | None = None) -> Path:
    cfg = Config()
    if chunk_points is not None:
        cfg = dataclasses.replace(cfg, io=dataclasses.replace(cfg.io, chunk_points=chunk_points))
    out.mkdir()
    forestslam.correct(root / "survey.laz", root / "trajectory.csv", out, cfg)
    return out / "corrected.laz"


@pytest.fixture(scope="module")
def small(saved_survey, tmp_path_factory) -> tuple[Path, Path, Path]:
    """The small survey's cloud and its corrections: written in one chunk (the default) and in many."""
    root = saved_survey("small", 5)
    one = corrected_cloud(root, tmp_path_factory.mktemp("readback") / "one_chunk")
    many = corrected_cloud(root, tmp_path_factory.mktemp("readback") / "many_chunks", SMALL_CHUNK)
    return root / "survey.laz", one, many


def test_the_cloud_is_bigger_than_the_small_chunk(small):
    src, _, _ = small
    with laspy.open(src) as reader:
        assert reader.header.point_count > 5 * SMALL_CHUNK


# Read chunks equal to the written ones and of a size that divides neither them nor the cloud.
@pytest.mark.parametrize("read_chunk", [SMALL_CHUNK, 7_919, 2_000_000])
@pytest.mark.parametrize("written", ["one chunk", "many chunks"])
def test_corrected_laz_reads_back_as_its_input_with_moved_xyz(small, check_read_back, written, read_chunk):
    src, one, many = small
    out = one if written == "one chunk" else many
    result = check_read_back(src, out, read_chunk)
    assert result["problems"] == []
    with laspy.open(src) as reader:
        assert result["points"] == reader.header.point_count
    # Compared with the input, not with itself: the correction moved the points.
    assert result["moved_mean_m"] > 0.0


def test_both_writes_hold_the_same_points(small):
    _, one, many = small
    a, b = laspy.read(one), laspy.read(many)
    assert a.header.point_count == b.header.point_count
    for name in a.point_format.dimension_names:
        assert np.array_equal(a[name], b[name]), name


def test_the_check_sees_a_changed_field_and_a_lost_point(small, check_read_back, tmp_path):
    src, one, _ = small
    las = laspy.read(one)
    las.intensity[[3, 40_000]] += 1
    changed = tmp_path / "changed.laz"
    las.write(changed)
    problems = check_read_back(src, changed, SMALL_CHUNK)["problems"]
    assert problems == ["field intensity differs at 2 points"]

    short = tmp_path / "short.laz"
    las = laspy.read(one)
    las.points = las.points[:-1]
    las.write(short)
    problems = check_read_back(src, short, SMALL_CHUNK)["problems"]
    assert any("header point count" in p for p in problems), problems
