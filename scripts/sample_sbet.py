"""Write the shipped sample's Applanix pair from its trajectory.csv: ``make sample-sbet``.

    python scripts/sample_sbet.py sample_clouds/boreal_sample

writes ``trajectory_sbet.out`` (the GNSS-IMU solution thinned from 200 Hz to 50 Hz: at 200 Hz the SBET
alone would be 2.9 MB, over the sample's 2 MB for the pair; POSPac exports at 50 Hz exist too) and
``smrmsg.out`` (its 1-σ at 10 Hz) beside it, through the simulator's :func:`write_sbet_pair` (EPSG:3067,
the sample LAS's CRS; heights ellipsoidal in both, N = 0). The other files of the folder are not touched.
"""

from __future__ import annotations

import sys
from pathlib import Path

from forestslam.io.las_header import read_las_info
from forestslam.io.trajectory import read_trajectory
from forestslam.simulate.output import write_sbet_pair

SAMPLE_SBET_RATE_HZ = 50.0


def write_sample_pair(folder: Path, rate_hz: float = SAMPLE_SBET_RATE_HZ) -> tuple[Path, Path]:
    """The pair of ``folder/trajectory.csv`` (around the origin of ``folder/survey.laz``), in ``folder``."""
    info = read_las_info(folder / "survey.laz")
    navigation = read_trajectory(folder / "trajectory.csv", origin_m=info.default_origin())
    return write_sbet_pair(folder / "trajectory_sbet.out", folder / "smrmsg.out", navigation, rate_hz=rate_hz)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python scripts/sample_sbet.py SAMPLE_FOLDER")
    for path in write_sample_pair(Path(sys.argv[1])):
        print(f"wrote {path} ({path.stat().st_size:,} bytes)")
