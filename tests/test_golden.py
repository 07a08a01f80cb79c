"""The shipped sample's outputs are those recorded in tests/golden/boreal_sample.json.

A refactoring must leave them unchanged. A change meant to change them re-records them with
``tests/golden/capture.py`` and says so in its commit.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from golden_record import record

GOLDEN = Path(__file__).parent / "golden" / "boreal_sample.json"


def _differences(want, got, where="", tol=1e-6):
    """Places where two records differ: numbers beyond ``tol`` (absolute or relative), anything else unequal."""
    if isinstance(want, dict) and isinstance(got, dict):
        out = [f"{where}.{k}: missing" for k in want.keys() - got.keys()]
        out += [f"{where}.{k}: unexpected" for k in got.keys() - want.keys()]
        for k in want.keys() & got.keys():
            out += _differences(want[k], got[k], f"{where}.{k}", tol)
        return out
    if isinstance(want, list) and isinstance(got, list):
        if len(want) != len(got):
            return [f"{where}: {len(want)} items recorded, {len(got)} now"]
        return [d for i, (a, b) in enumerate(zip(want, got)) for d in _differences(a, b, f"{where}[{i}]", tol)]
    numbers = (int, float)
    if isinstance(want, numbers) and isinstance(got, numbers) and not isinstance(want, bool):
        if math.isnan(want) and math.isnan(got):
            return []
        return [] if math.isclose(want, got, rel_tol=tol, abs_tol=tol) else [f"{where}: {want!r} recorded, {got!r} now"]
    return [] if want == got else [f"{where}: {want!r} recorded, {got!r} now"]


def test_the_differences_finder_sees_a_changed_number_and_ignores_rounding():
    assert _differences({"a": [1.0, 2.0]}, {"a": [1.0, 2.0 + 1e-9]}) == []
    assert _differences({"a": [1.0, 2.0]}, {"a": [1.0, 2.001]}) == [".a[1]: 2.0 recorded, 2.001 now"]
    assert _differences({"a": 1}, {"b": 1}) == [".a: missing", ".b: unexpected"]


@pytest.mark.slow
def test_the_sample_outputs_are_unchanged(tmp_path):
    want = json.loads(GOLDEN.read_text())
    got = json.loads(json.dumps(record(tmp_path / "out")))
    diffs = _differences(want, got)
    assert not diffs, f"{len(diffs)} differences from {GOLDEN.name}, the first: " + "; ".join(diffs[:10])
