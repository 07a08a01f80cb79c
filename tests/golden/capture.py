"""Capture the shipped sample's correction outputs as the golden record that tests/test_golden.py compares.

Run from the project root when a change is *meant* to change the sample's outputs, and say so in its commit:

    .venv/bin/python tests/golden/capture.py

The record holds every number of the outputs that a run decides (trajectory, stems, report figures) and
the corrected cloud's coordinates at 4 000 fixed points plus their moments; timings, dates and paths are
left out.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))

from golden_record import record  # noqa: E402

if __name__ == "__main__":
    import json

    with tempfile.TemporaryDirectory() as tmp:
        rec = record(Path(tmp) / "out")
    out = ROOT / "tests" / "golden" / "boreal_sample.json"
    out.write_text(json.dumps(rec, indent=1, sort_keys=True) + "\n")
    print(f"wrote {out}")
