"""Batch benchmark: a campaign serially, then on Dask, and whether the corrected trajectories agree.

  .venv/bin/python bench/bench_batch.py MANIFEST --out DIR [--scheduler tcp://127.0.0.1:8786]
                                        [--workers 1] [--skip-serial]

MANIFEST is a CSV manifest or a folder of survey folders (see forestslam.batch.read_manifest), e.g. made with
`forestslam simulate DIR/seed1 --scene sample --seed 1 --duration 75` for seeds 1..3.
Runs every job with `correct` in this process (DIR/serial/NAME), then with `run_batch` on a local cluster
(DIR/local) or on the given scheduler (DIR/scheduler), and prints per survey the two wall times and
whether the corrected trajectories are bit-identical (SHA-256 of time, xyz, quaternion arrays).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from forestslam.batch import read_manifest, run_batch, trajectory_digest
from forestslam.config import load_config
from forestslam.pipeline import correct


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("manifest", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--scheduler", default=None)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--config", default=None)
    ap.add_argument("--skip-serial", action="store_true", help="reuse DIR/serial/digests.json of an earlier run")
    args = ap.parse_args()
    cfg = load_config(args.config)
    jobs = read_manifest(args.manifest)
    serial_file = args.out / "serial" / "digests.json"
    if args.skip_serial:
        serial = json.loads(serial_file.read_text())
    else:
        serial = {}
        t_all = time.perf_counter()
        for job in jobs:
            out = args.out / "serial" / job.name
            out.mkdir(parents=True, exist_ok=True)
            t0 = time.perf_counter()
            res = correct(job.survey, job.trajectory, out, load_config(job.config_path) if job.config_path else cfg)
            serial[job.name] = {
                "time_s": time.perf_counter() - t0,
                "sha256": trajectory_digest(res.corrected_trajectory),
            }
            print(f"serial {job.name}: {serial[job.name]['time_s']:.1f} s", flush=True)
        serial["_total_s"] = time.perf_counter() - t_all
        serial_file.write_text(json.dumps(serial, indent=2))
    target = args.out / ("scheduler" if args.scheduler else "local")
    summary = run_batch(
        jobs,
        target,
        cfg,
        scheduler=args.scheduler,
        workers=args.workers,
        overwrite=True,
        progress=lambda r, d, n: print(f"[{d}/{n}] {r.name}: {r.status}", flush=True),
    )
    print(summary.to_text())
    print(f"\n{'name':10s} {'serial s':>9s} {'batch s':>8s}  identical")
    for r in summary.rows:
        same = "yes" if r.trajectory_sha256 and r.trajectory_sha256 == serial[r.name]["sha256"] else "NO"
        print(f"{r.name:10s} {serial[r.name]['time_s']:9.1f} {r.time_s or 0:8.1f}  {same}")
    print(f"{'total':10s} {serial['_total_s']:9.1f} {summary.wall_time_s:8.1f}  (batch: wall time incl. cluster start)")


if __name__ == "__main__":
    main()
