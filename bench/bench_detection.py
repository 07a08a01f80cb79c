"""Stem detection benchmark: completeness and correctness against the simulator's truth, without and
with the 1.0–4.0 m column as evidence (``fit_stems(..., column=...)``). Run on demand, not a test:

    .venv/bin/python bench/bench_detection.py [--scenes sparse_pine,sloped_mixed,dense_spruce] [--seeds 1,2]
                                              [--scanners profiler,tilted_profiler,backpack_spinning]
                                              [--duration S] [--cache DIR] [--out bench/results/detection.md]

Per scene, seed and scanner it simulates a survey, runs the front-end (``run_frontend_points``) on the
TRUE point positions (``survey.true_xyz_m()``: the trajectory error is not what is measured here), cuts
the 1.0–4.0 m column from the same points with the front-end's DTM, and refits the stems with it.

Definitions:

* eligible reference tree: DBH ≥ 10 cm, ≥ 20 truth-labelled stem hits 1.0–1.6 m above the stem base,
  and ≥ 30 % of the circle covered by them (``arc_fraction`` around the true centre at 1.3 m, the
  detector's gap rule ``stems.arc_bin_deg``);
* matching: one-to-one (``forestslam.report.metrics.match_stems``, the report's own) between detections
  and ALL reference trees within 0.25 m; completeness = matched eligible / eligible; correctness =
  matched detections / detections;
* centre and DBH RMSE over the matched eligible trees; "from column": detections flagged FROM_COLUMN,
  and their centre and DBH error where matched;
* misses are split into: true DBH < 10.5 cm (at the detector's 10 cm limit: a circle measured a few
  millimetres narrow is dropped), overlapping (the tree's stem at 1.3 m intersects another reference
  stem's: centres closer than the sum of the radii, which no detector can split into two circles; the
  simulator's stem placement lets a few such pairs through) and other.

Scanners: the presets of ``forestslam.simulate.with_scanner`` (``configs/scanners/``), chosen as in
bench_correct.py (``scene_with_scanner``; a tilted profiler emulated until the presets exist).
Truth labels are read here only, never by the pipeline.
"""

from __future__ import annotations

import argparse
import pickle
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.distance import cdist

from forestslam.config import Config
from forestslam.frontend import run_frontend_points
from forestslam.frontend.quality import FROM_COLUMN
from forestslam.frontend.slices import extract_slice
from forestslam.frontend.stems import fit_stems
from forestslam.geometry.circles import arc_fraction
from forestslam.report.metrics import match_stems
from forestslam.simulate import load_scene, simulate_survey
from forestslam.simulate.scanner import STEM

from bench_correct import SCANNERS, scene_with_scanner  # bench/ is on sys.path when this runs

GATE_M = 0.25
MIN_DBH_M, MIN_HITS, MIN_ARC = 0.10, 20, 0.30
COLUMN_M = (1.0, 4.0)


def prepare(name: str, seed: int, scanner: str, duration_s: float | None, cfg: Config, cache: Path | None) -> dict:
    """Simulate, run the front-end on the true points, cut the column; what scoring needs (cached)."""
    path = None if cache is None else cache / f"{name}_{seed}_{scanner}_{duration_s or 'full'}.pkl"
    if path is not None and path.exists():
        return pickle.loads(path.read_bytes())
    t0 = time.perf_counter()
    scene = scene_with_scanner(load_scene(name), scanner)
    if scene is None:
        raise SystemExit(f"no scanner preset {scanner!r} (forestslam.simulate.with_scanner)")
    survey = simulate_survey(scene, seed, duration_s=duration_s)
    sim_s = time.perf_counter() - t0
    xyz_true = survey.true_xyz_m()
    t = survey.gps_time_s
    t0 = time.perf_counter()
    fe = run_frontend_points(xyz_true, t, cfg, origin_m=survey.origin_m, observe=False)
    fe_s = time.perf_counter() - t0
    column = extract_slice(xyz_true, t, fe.ground, *COLUMN_M)
    # Truth per reference tree: stem hits at breast height, their arc.
    ref, trees = survey.reference, survey.stand.trees
    cls, tree = survey.fields["truth_class"], survey.fields["truth_tree"]
    idx = np.flatnonzero(cls == STEM)
    h = xyz_true[idx, 2] - trees.base_z_m[tree[idx]]
    idx = idx[(h >= 1.0) & (h < 1.6)]
    idx = idx[np.argsort(tree[idx], kind="stable")]
    hits, arc = np.zeros(len(ref["id"]), int), np.zeros(len(ref["id"]))
    for run in np.split(idx, np.flatnonzero(np.diff(tree[idx])) + 1):
        if len(run):
            k = tree[run[0]]
            hits[k] = len(run)
            arc[k] = arc_fraction(xyz_true[run, :2], np.array([ref["x"][k], ref["y"][k]]), cfg.stems.arc_bin_deg)
    data = dict(
        scene=name,
        seed=seed,
        scanner=scanner,
        points=len(t),
        sim_s=sim_s,
        frontend_s=fe_s,
        fe=fe,
        column=column,
        ref_xy=np.column_stack([ref["x"], ref["y"]]),
        ref_dbh=np.asarray(ref["dbh"]),
        hits=hits,
        arc=arc,
    )
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(pickle.dumps(data))
    return data


def score(stems, data: dict) -> dict:
    ref_xy, ref_dbh = data["ref_xy"], data["ref_dbh"]
    elig = (ref_dbh >= MIN_DBH_M) & (data["hits"] >= MIN_HITS) & (data["arc"] >= MIN_ARC)
    m = match_stems(stems.xy_m, ref_xy, gate_m=GATE_M)
    r, c = m.detected, m.reference
    me = elig[c]

    def rms(a):
        return float(np.sqrt(np.mean(np.square(a)))) if len(a) else float("nan")

    col = (stems.quality & FROM_COLUMN) > 0
    col_matched = col[r]
    missed = np.setdiff1d(np.flatnonzero(elig), c[me])
    at_limit = ref_dbh[missed] < 0.105
    gap = cdist(ref_xy[missed], ref_xy) - (ref_dbh[missed, None] + ref_dbh[None, :]) / 2
    gap[np.arange(len(missed)), missed] = np.inf
    overlap = (np.min(gap, axis=1, initial=np.inf) < 0) & ~at_limit
    return dict(
        eligible=int(elig.sum()),
        missed_limit=int(at_limit.sum()),
        missed_overlap=int(overlap.sum()),
        missed_other=int(len(missed) - at_limit.sum() - overlap.sum()),
        detected=len(stems),
        matched_eligible=int(me.sum()),
        completeness=float(me.sum() / max(elig.sum(), 1)),
        correctness=len(r) / max(len(stems), 1),
        false=len(stems) - len(r),
        centre_rmse_m=rms(np.hypot(*(stems.xy_m[r[me]] - ref_xy[c[me]]).T)),
        dbh_rmse_m=rms(stems.dbh_m[r[me]] - ref_dbh[c[me]]),
        from_column=int(col.sum()),
        col_dbh_rmse_m=rms(stems.dbh_m[r[col_matched]] - ref_dbh[c[col_matched]]),
        col_centre_rmse_m=rms(np.hypot(*(stems.xy_m[r[col_matched]] - ref_xy[c[col_matched]]).T)),
        missed=[
            (int(k), int(data["hits"][k]), round(float(data["arc"][k]), 2), round(float(ref_dbh[k]), 3)) for k in missed
        ],
        false_at=[tuple(np.round(stems.xy_m[k], 2)) for k in np.setdiff1d(np.arange(len(stems)), r)],
    )


def run(data: dict, cfg: Config, with_column: bool):
    fe = data["fe"]
    t0 = time.perf_counter()
    stems = fit_stems(
        fe.dbh_slice,
        fe.ground,
        cfg.stems,
        cfg.slices,
        origin_m=fe.origin_m,
        gap_s=cfg.observations.gap_s,
        surface_mask=fe.dbh_surface_mask,
        **({"column": data["column"]} if with_column else {}),
    )
    return stems, time.perf_counter() - t0


HEADER = (
    "| scene | seed | scanner | points | eligible | column | detected | from column | completeness | "
    "correctness | false | misses: DBH < 10.5 cm / overlapping / other | centre RMSE cm | DBH RMSE cm "
    "| from column: centre / DBH RMSE cm | fit_stems s |"
)


def table_row(data: dict, label: str, s: dict, seconds: float) -> str:
    return (
        f"| {data['scene']} | {data['seed']} | {data['scanner']} | {data['points']:,} | {s['eligible']} | {label} "
        f"| {s['detected']} | {s['from_column']} | {s['completeness']:.3f} | {s['correctness']:.3f} | {s['false']} "
        f"| {s['missed_limit']} / {s['missed_overlap']} / {s['missed_other']} "
        f"| {100 * s['centre_rmse_m']:.2f} | {100 * s['dbh_rmse_m']:.2f} "
        f"| {100 * s['col_centre_rmse_m']:.2f} / {100 * s['col_dbh_rmse_m']:.2f} "
        f"| {seconds:.1f} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", default="sparse_pine,sloped_mixed,dense_spruce")
    ap.add_argument("--seeds", default="1,2")
    ap.add_argument("--scanners", default=",".join(SCANNERS))
    ap.add_argument("--duration", type=float, default=None, help="survey length, s (default: the scene's)")
    ap.add_argument(
        "--cache",
        type=Path,
        default=None,
        help="keep the simulated front-end inputs here (re-runs skip the simulation)",
    )
    ap.add_argument("--out", type=Path, default=None, help="also write the table here (markdown)")
    ap.add_argument("--no-column", action="store_true", help="only the breast-height slice")
    ap.add_argument("--verbose", action="store_true", help="list misses and false detections")
    args = ap.parse_args()
    cfg = Config()
    lines = [HEADER, "|" + "---|" * (HEADER.count("|") - 1)]
    print("\n".join(lines), flush=True)
    totals = {False: [0, 0, 0, 0, 0, 0, 0], True: [0, 0, 0, 0, 0, 0, 0]}
    for name in args.scenes.split(","):
        for seed in (int(k) for k in args.seeds.split(",")):
            for scanner in args.scanners.split(","):
                data = prepare(name, seed, scanner, args.duration, cfg, args.cache)
                for with_column in (False,) if args.no_column else (False, True):
                    stems, seconds = run(data, cfg, with_column)
                    s = score(stems, data)
                    tot = totals[with_column]
                    tot[0] += s["matched_eligible"]
                    tot[1] += s["eligible"]
                    tot[2] += s["detected"] - s["false"]
                    tot[3] += s["detected"]
                    tot[4] += s["missed_limit"]
                    tot[5] += s["missed_overlap"]
                    tot[6] += s["missed_other"]
                    lines.append(table_row(data, "with" if with_column else "without", s, seconds))
                    print(lines[-1], flush=True)
                    if args.verbose:
                        print(f"    missed (tree, hits, arc, dbh): {s['missed']}", file=sys.stderr)
                        print(f"    false at: {s['false_at']}", file=sys.stderr)
    for with_column, (me, el, md, det, m1, m2, m3) in totals.items():
        if el:
            lines.append(
                f"| all | | | | {el} | {'with' if with_column else 'without'} | {det} | | "
                f"{me / el:.3f} | {md / max(det, 1):.3f} | {det - md} | {m1} / {m2} / {m3} | | | | |"
            )
            print(lines[-1], flush=True)
    if args.out is not None:
        # The command without --cache (which only skips re-simulating: the simulator is deterministic).
        argv, skip = [], False
        for a in sys.argv[1:]:
            if skip or a == "--cache" or a.startswith("--cache="):
                skip = a == "--cache"
                continue
            argv.append(a)
        code = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(
            f"`.venv/bin/python bench/bench_detection.py {' '.join(argv)}`\n\n"
            f"{time.strftime('%Y-%m-%d')}, code {code}; definitions in the script's docstring.\n\n"
            + "\n".join(lines)
            + "\n"
        )


if __name__ == "__main__":
    main()
