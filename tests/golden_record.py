"""The sample's correction outputs as one comparable record (see tests/golden/capture.py)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_clouds" / "boreal_sample"
CLOUD_PICKS = 4_000
# Keys of report.json that change from run to run or machine to machine without the method changing.
VOLATILE = {
    "timings_s",
    "inputs",
    "outputs",
    "created",
    "date",
    "path",
    "paths",
    "version",
    "machine",
    "elapsed_s",
    "build_s",
    "solve_s",
    "seconds",
}


def _numbers(obj):
    """report.json without its volatile keys."""
    if isinstance(obj, dict):
        return {k: _numbers(v) for k, v in obj.items() if k not in VOLATILE}
    if isinstance(obj, list):
        return [_numbers(v) for v in obj]
    return obj


def _table(path: Path) -> dict[str, list]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    cols: dict[str, list] = {}
    for row in rows:
        for k, v in row.items():
            try:
                cols.setdefault(k, []).append(float(v))
            except (TypeError, ValueError):
                cols.setdefault(k, []).append(v)
    return cols


def record(out_dir: Path) -> dict:
    import laspy

    import forestslam

    out_dir.mkdir(parents=True, exist_ok=True)
    forestslam.correct(SAMPLE / "survey.laz", SAMPLE / "trajectory.csv", out_dir)
    las = laspy.read(out_dir / "corrected.laz")
    xyz = np.column_stack([las.x, las.y, las.z])
    picks = np.random.default_rng(0).choice(len(xyz), size=min(CLOUD_PICKS, len(xyz)), replace=False)
    picks.sort()
    traj = np.genfromtxt(out_dir / "trajectory_corrected.csv", delimiter=",", names=True, comments="#")
    return {
        "report": _numbers(json.loads((out_dir / "report.json").read_text())),
        "stems": _table(out_dir / "stems.csv"),
        "stems_input": _table(out_dir / "stems_input.csv"),
        "trajectory": {name: traj[name][::200].tolist() for name in traj.dtype.names},
        "trajectory_rows": int(len(traj)),
        "cloud": {
            "points": int(len(xyz)),
            "picks": picks.tolist(),
            "xyz": xyz[picks].tolist(),
            "mean": xyz.mean(axis=0).tolist(),
            "std": xyz.std(axis=0).tolist(),
        },
        "files": sorted(p.name for p in out_dir.iterdir()),
    }
