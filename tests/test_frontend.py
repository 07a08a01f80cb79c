"""The streamed front-end: each pass decompresses only what it uses, with the result of a full read."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import laspy
import numpy as np
import pytest

from forestslam.frontend import run_frontend
from forestslam.io import las_read

SAMPLE = Path(__file__).resolve().parents[1] / "sample_clouds" / "boreal_sample" / "survey.laz"


def _assert_same(a, b, where="front-end") -> None:
    """Dataclasses, arrays (to the bit) and scalars equal all the way down."""
    if dataclasses.is_dataclass(a):
        for f in dataclasses.fields(a):
            _assert_same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), where
    else:
        assert a == b, where


@pytest.mark.slow
def test_passes_decompress_only_what_they_use_and_find_the_same(monkeypatch):
    asked = []
    real = las_read.iter_point_chunks

    def spy(*args, **kwargs):
        asked.append(kwargs.get("gps_time", True))
        return real(*args, **kwargs)

    monkeypatch.setattr(las_read, "iter_point_chunks", spy)
    selected = run_frontend(SAMPLE)
    assert asked == [False, True]  # DTM from x, y, z; the slices with their times
    monkeypatch.setattr(las_read, "_selection_for", lambda *_: laspy.DecompressionSelection.all())
    everything = run_frontend(SAMPLE)

    assert len(selected.stems) > 10 and selected.observations is not None and len(selected.observations) > 10
    assert selected.dbh_slice.gps_time_s is not None
    _assert_same(selected, everything)
