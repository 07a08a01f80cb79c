"""Simulator benchmark: per scene, point count, duration, generation time, double-stem offset.

Run on demand (not a test):  .venv/bin/python bench/bench_simulate.py [--scenes a,b] [--seed N] [--duration S]
Prints a table; with --check it also regenerates each scene and asserts it is bit-identical (determinism).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from forestslam.simulate import load_scene, simulate_survey


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenes", default="sparse_pine,dense_spruce,sloped_mixed,sample")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=None, help="override survey length (s)")
    ap.add_argument("--check", action="store_true", help="regenerate and compare (determinism)")
    args = ap.parse_args()
    rows = []
    for name in args.scenes.split(","):
        t0 = time.perf_counter()
        s = simulate_survey(load_scene(name), args.seed, duration_s=args.duration)
        wall = time.perf_counter() - t0
        same = ""
        if args.check:
            again = simulate_survey(load_scene(name), args.seed, duration_s=args.duration)
            same = (
                "yes"
                if (np.array_equal(again.xyz_m, s.xyz_m) and np.array_equal(again.gps_time_s, s.gps_time_s))
                else "NO"
            )
        m = s.summary
        rows.append(
            (
                name,
                m["points"],
                m["duration_s"],
                m["poses"],
                m["stems"],
                m["trees_seen_on_2plus_passes"],
                m["median_double_stem_offset_m"],
                m["horizontal_error_m"]["max"],
                m["heading_error_deg_max"],
                wall,
                same,
            )
        )
    head = (
        "scene",
        "points",
        "duration_s",
        "poses",
        "stems",
        "trees_2+_passes",
        "median_offset_m",
        "max_err_xy_m",
        "max_err_yaw_deg",
        "gen_time_s",
        "deterministic",
    )
    print(" | ".join(head))
    for r in rows:
        print(" | ".join(f"{v:,}" if isinstance(v, int) else f"{v:.3f}" if isinstance(v, float) else str(v) for v in r))


if __name__ == "__main__":
    main()
