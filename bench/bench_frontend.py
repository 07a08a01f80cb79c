"""Front-end benchmark: DTM, stems and DBH against the simulator's truth; observations on drifted surveys.

Run on demand (not a test), from the repository root:

    .venv/bin/python bench/bench_frontend.py                       # three scenes, seed 1, 200 s each
    .venv/bin/python bench/bench_frontend.py --scenes sparse_pine --duration 120
    .venv/bin/python bench/bench_frontend.py --dendromatics /tmp/dendro-venv/bin/python   # 3DFin's engine beside ours
    .venv/bin/python bench/bench_frontend.py --big 20000000        # streamed LAZ throughput on a tiled 20 M cloud

Definitions (printed with the table):

* truth run: the cloud re-georeferenced with the TRUE trajectory (``survey.true_xyz_m()``);
* DTM RMSE: DTM nodes inside the plot (under canopy) that rest on ground returns, against the exact terrain;
* eligible stems: reference DBH ≥ 10 cm and ≥ 30 % of the circle seen — the arc fraction (same gap rule
  as the detector, ``stems.arc_bin_deg``) of the truth-labelled stem points 1.0–1.6 m above the stem base
  around the true centre;
* matching: one-to-one (``linear_sum_assignment``) between detections and ALL reference stems within
  0.5 m; completeness = matched eligible / eligible; correctness = matched detections / detections;
  centre and DBH RMSE over the matched eligible stems;
* drifted run: the cloud as delivered (``survey.xyz_m``, erroneous trajectory); a true pass
  (``stem_passes``: truth stem points 3.0–3.5 m, split at 1 s gaps) is observed when an observation's
  inliers are mostly that tree's stem points and its time window overlaps the pass; the table gives the
  fraction of trees (DBH ≥ 10 cm) seen on ≥ 2 passes whose every pass is observed, and the median error
  of observation centres against the tree's axis displaced as that pass was.

Truth labels are read here only, never by the pipeline.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from forestslam.config import Config
from forestslam.frontend import run_frontend, run_frontend_points
from forestslam.frontend.ground import DtmAccumulator
from forestslam.geometry.circles import arc_fraction
from forestslam.report.metrics import match_stems
from forestslam.simulate import load_scene, simulate_survey, stem_passes
from forestslam.simulate.scanner import STEM

MATCH_M = 0.5

# Run by the dendromatics interpreter (a separate venv: never a dependency of forestslam). 3DFin's
# default pipeline: CSF ground, 0.7–3.5 m stripe, verticality clustering, individualisation, sections.
_DENDRO_RUNNER = r"""
import json, sys, time
import numpy as np
import dendromatics as dm
xyz = np.load(sys.argv[1])["xyz"]
n_points = int(sys.argv[3])  # smallest stem in the stripe, points (3DFin default 1000: dense TLS)
relaxed = sys.argv[4] == "1"  # sections: 20 cm thick, 15 points, 5 of 16 sectors (defaults 10 cm, 80, 9)
t0 = time.perf_counter()
dtm = dm.clean_cloth(dm.generate_dtm(xyz, cloth_resolution=0.7))
z0 = dm.normalize_heights(xyz, dtm)
coords = np.column_stack([xyz, z0])
stripe = coords[(z0 > 0.7) & (z0 < 3.5)]
clust = dm.verticality_clustering(stripe, scale=0.1, vert_threshold=0.7, n_points=n_points, n_iter=2,
                                  resolution_xy=0.02, resolution_z=0.02, n_digits=5)
assigned, tree_vector, _ = dm.individualize_trees(coords, clust, resolution_z=0.035, resolution_xy=0.035,
                                                  stripe_lower_limit=0.7, stripe_upper_limit=3.5, h_range=0.7,
                                                  d_max=1.5, min_points=20, d=15, max_dev=25,
                                                  resolution_heights=0.3, n_digits=5)
sel = (assigned[:, 5] < 1.0) & (assigned[:, 3] > 0.3) & (assigned[:, 3] < 5.05)
stems = dm.verticality_clustering(assigned[sel], scale=0.1, vert_threshold=0.7, n_points=n_points, n_iter=2,
                                  resolution_xy=0.02, resolution_z=0.02, n_digits=5)[:, 0:6]
sections = np.arange(0.3, 5.0, 0.2)
extra = dict(section_width=0.1, n_points_section=15, min_n_sectors=5) if relaxed else dict(section_width=0.05)
X_c, Y_c, R, check, _, sector_perct, n_in = dm.compute_sections(stems, sections, R_min=0.03, R_max=0.5, **extra)
outliers = dm.tilt_detection(X_c, Y_c, R, sections, w_1=3, w_2=1)
dbh, loc = dm.tree_locator(sections, X_c, Y_c, tree_vector, sector_perct, R, outliers)
json.dump({"x": loc[:, 0].tolist(), "y": loc[:, 1].tolist(), "dbh": dbh[:, 0].tolist(),
           "seconds": time.perf_counter() - t0}, open(sys.argv[2], "w"))
"""


def eligible_stems(survey, xyz_true, bin_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(eligible mask, arc fraction) per reference stem, from the truth-labelled stem points at DBH height."""
    ref, trees = survey.reference, survey.stand.trees
    cls, tree = survey.fields["truth_class"], survey.fields["truth_tree"]
    idx = np.flatnonzero(cls == STEM)
    h = xyz_true[idx, 2] - trees.base_z_m[tree[idx]]
    idx = idx[(h >= 1.0) & (h < 1.6)]
    arc = np.zeros(len(ref["id"]))
    order = np.argsort(tree[idx], kind="stable")
    idx = idx[order]
    for run in np.split(idx, np.flatnonzero(np.diff(tree[idx])) + 1):
        if len(run):
            k = tree[run[0]]
            arc[k] = arc_fraction(xyz_true[run, :2], np.array([ref["x"][k], ref["y"][k]]), bin_deg)
    return (ref["dbh"] >= 0.10) & (arc >= 0.30), arc


def stem_scores(det_xy, det_dbh, survey, elig) -> dict:
    ref = survey.reference
    ref_xy = np.column_stack([ref["x"], ref["y"]])
    m = match_stems(det_xy, ref_xy, gate_m=MATCH_M)
    r, c = m.detected, m.reference
    me = elig[c]
    d_pos = np.hypot(*(det_xy[r[me]] - ref_xy[c[me]]).T)
    d_dbh = det_dbh[r[me]] - ref["dbh"][c[me]]

    def rms(a):
        return float(np.sqrt(np.mean(a**2))) if len(a) else float("nan")

    return {
        "detected": len(det_xy),
        "eligible": int(elig.sum()),
        "completeness": float(me.sum() / max(elig.sum(), 1)),
        "correctness": len(r) / max(len(det_xy), 1),
        "centre_rmse_m": rms(d_pos),
        "dbh_rmse_m": rms(d_dbh),
        "dbh_bias_m": float(np.mean(d_dbh)) if len(d_dbh) else float("nan"),
    }


def dtm_scores(model, survey) -> dict:
    X, Y = model.node_xy_m()
    p = survey.scene.plot
    under = (X >= 0) & (X <= p.size_x_m) & (Y >= 0) & (Y <= p.size_y_m)
    err = model.heights_m - survey.terrain.height(X, Y)
    v = under & model.valid
    return {
        "rmse_m": float(np.sqrt(np.mean(err[v] ** 2))),
        "bias_m": float(np.mean(err[v])),
        "coverage": float(v.sum() / under.sum()),
        "p99_m": float(np.percentile(np.abs(err[v]), 99)),
    }


def observation_scores(obs, survey, slice_middle_m: float) -> dict:
    """Passes of trees seen twice or more that have an observation, and the observations' centre error."""
    t = survey.gps_time_s
    passes = stem_passes(survey)
    trees = survey.stand.trees
    owner_tree = np.where(survey.fields["truth_class"] == STEM, survey.fields["truth_tree"], -1)
    p_tree = np.array([tr for tr, _ in passes])
    p_t0 = np.array([t[idx].min() for _, idx in passes])
    p_t1 = np.array([t[idx].max() for _, idx in passes])
    # How each pass was displaced by the trajectory error (its points: delivered − true).
    p_shift = np.array([(survey.xyz_m[idx] - survey.true_xyz_m(idx))[:, :2].mean(axis=0) for _, idx in passes])
    covered = np.zeros(len(passes), bool)
    centre_err, false_obs = [], 0
    for k in range(len(obs)):
        rows = obs.rows(k)
        owners = owner_tree[obs.point_index[rows][obs.inlier[rows]]]
        vals, cnt = np.unique(owners, return_counts=True)
        best = vals[np.argmax(cnt)]
        if best < 0 or cnt.max() < 0.5 * len(owners):
            false_obs += 1
            continue
        hit = np.flatnonzero((p_tree == best) & (p_t0 <= obs.t_end_s[k] + 0.5) & (p_t1 >= obs.t_start_s[k] - 0.5))
        covered[hit] = True
        if len(hit):
            axis = trees.axis_point(np.array([best]), np.array([slice_middle_m]))[0, :2]
            centre_err.append(np.hypot(*(obs.centre_xy_m[k] - axis - p_shift[hit[0]])))
    by_tree: dict[int, list[int]] = {}
    for k, (tr, _) in enumerate(passes):
        by_tree.setdefault(tr, []).append(k)
    multi = [tr for tr, ks in by_tree.items() if len(ks) >= 2 and trees.dbh_m[tr] >= 0.10]
    multi_all = [tr for tr, ks in by_tree.items() if len(ks) >= 2]

    def frac(trs):
        return float(np.mean([covered[by_tree[tr]].all() for tr in trs])) if trs else float("nan")

    ce = np.asarray(centre_err)
    return {
        "observations": len(obs),
        "false_observations": false_obs,
        "trees_2plus": len(multi),
        "all_passes_observed": frac(multi),
        "all_passes_observed_any_dbh": frac(multi_all),
        "centre_err_median_m": float(np.median(ce)) if len(ce) else float("nan"),
        "centre_err_p90_m": float(np.percentile(ce, 90)) if len(ce) else float("nan"),
    }


def run_dendromatics(python: str, xyz: np.ndarray, timeout_s: float, n_points: int, relaxed: bool) -> dict | None:
    with tempfile.TemporaryDirectory() as tmp:
        npz, out, script = Path(tmp) / "cloud.npz", Path(tmp) / "out.json", Path(tmp) / "runner.py"
        np.savez(npz, xyz=xyz)
        script.write_text(_DENDRO_RUNNER)
        try:
            proc = subprocess.run(
                [python, str(script), str(npz), str(out), str(n_points), "1" if relaxed else "0"],
                capture_output=True,
                text=True,
                timeout=timeout_s,
            )
        except subprocess.TimeoutExpired:
            print(f"  dendromatics: no result within {timeout_s:.0f} s", file=sys.stderr)
            return None
        if proc.returncode != 0 or not out.exists():
            print(f"  dendromatics failed: {proc.stderr.strip().splitlines()[-1:] or proc.returncode}", file=sys.stderr)
            return None
        return json.loads(out.read_text())


def bench_scene(name: str, seed: int, duration_s: float, cfg: Config, dendro: str | None, dendro_timeout: float):
    t0 = time.perf_counter()
    survey = simulate_survey(load_scene(name), seed, duration_s=duration_s)
    sim_s = time.perf_counter() - t0
    t = survey.gps_time_s
    xyz_true = survey.true_xyz_m()
    # Truth-georeferenced cloud: DTM, stems, DBH.
    t0 = time.perf_counter()
    fe = run_frontend_points(xyz_true, t, cfg, trajectory=survey.truth, origin_m=survey.origin_m, observe=False)
    truth_s = time.perf_counter() - t0
    first_pass = DtmAccumulator(cfg.ground)  # the front-end's first pass alone: ground candidates, no refinement
    first_pass.add(xyz_true)
    one_pass = first_pass.finish()
    elig, _ = eligible_stems(survey, xyz_true, cfg.stems.arc_bin_deg)
    row = {
        "scene": name,
        "points": len(t),
        "simulate_s": sim_s,
        "truth_frontend_s": truth_s,
        "dtm": dtm_scores(fe.ground, survey),
        "dtm_one_pass": dtm_scores(one_pass, survey),
        "stems": stem_scores(fe.stems.xy_m, fe.stems.dbh_m, survey, elig),
    }
    # Drifted cloud as delivered: observations per pass.
    t0 = time.perf_counter()
    fe_err = run_frontend_points(survey.xyz_m, t, cfg, trajectory=survey.navigation, origin_m=survey.origin_m)
    row["drifted_frontend_s"] = time.perf_counter() - t0
    middle = (cfg.slices.correction_min_m + cfg.slices.correction_max_m) / 2
    row["obs"] = observation_scores(fe_err.observations, survey, middle)
    variants = (("dendromatics", 1000, False), ("dendro relax", 100, True)) if dendro else ()
    for label, n_points, relaxed in variants:
        # 3DFin's defaults (made for dense TLS), then relaxed for MLS density and one-sided arcs.
        res = run_dendromatics(dendro, xyz_true, dendro_timeout, n_points, relaxed)
        if res is not None:
            xy = np.column_stack([res["x"], res["y"]])
            dbh = np.asarray(res["dbh"])
            keep = dbh > 0  # tree_locator gives 0 where no DBH could be computed
            row.setdefault("dendromatics", {})[label] = {
                **stem_scores(xy[keep], dbh[keep], survey, elig),
                "seconds": res["seconds"],
                "trees_without_dbh": int((~keep).sum()),
            }
    return row


def print_table(rows: list[dict]) -> None:
    head = (
        f"{'scene':13s} {'points':>9s} {'DTM RMSE cm 1p/2p':>17s} {'cover':>6s} {'elig':>5s} {'det':>4s} "
        f"{'compl':>6s} {'corr':>6s} {'ctr RMSE cm':>11s} {'DBH RMSE cm':>11s} {'DBH bias cm':>11s} "
        f"{'t truth s':>9s}"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        d, d1, s = r["dtm"], r["dtm_one_pass"], r["stems"]
        print(
            f"{r['scene']:13s} {r['points']:>9,d} {100 * d1['rmse_m']:>8.2f}/{100 * d['rmse_m']:<8.2f} "
            f"{d['coverage']:>6.3f} {s['eligible']:>5d} {s['detected']:>4d} {s['completeness']:>6.3f} "
            f"{s['correctness']:>6.3f} {100 * s['centre_rmse_m']:>11.2f} {100 * s['dbh_rmse_m']:>11.2f} "
            f"{100 * s['dbh_bias_m']:>+11.2f} {r['truth_frontend_s']:>9.1f}"
        )
        for label, m in r.get("dendromatics", {}).items():
            print(
                f"{'  ' + label:13s} {'':>9s} {'':>17s} {'':>6s} {m['eligible']:>5d} {m['detected']:>4d} "
                f"{m['completeness']:>6.3f} {m['correctness']:>6.3f} {100 * m['centre_rmse_m']:>11.2f} "
                f"{100 * m['dbh_rmse_m']:>11.2f} {100 * m['dbh_bias_m']:>+11.2f} {m['seconds']:>9.1f}"
            )
    print()
    head = (
        f"{'drifted':13s} {'obs':>5s} {'false':>5s} {'trees 2+ passes':>15s} {'all passes observed':>19s} "
        f"{'(any DBH)':>9s} {'ctr err med/p90 cm':>18s} {'t drifted s':>11s}"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        o = r["obs"]
        print(
            f"{r['scene']:13s} {o['observations']:>5d} {o['false_observations']:>5d} {o['trees_2plus']:>15d} "
            f"{o['all_passes_observed']:>19.3f} {o['all_passes_observed_any_dbh']:>9.3f} "
            f"{100 * o['centre_err_median_m']:>8.2f}/{100 * o['centre_err_p90_m']:<9.2f} "
            f"{r['drifted_frontend_s']:>11.1f}"
        )


def bench_big(n_points: int, cfg: Config) -> None:
    """Stream a tiled LAZ of about n_points through run_frontend and time it (throughput, not accuracy)."""
    from forestslam.io.crs import EPSG_3067_WKT
    from forestslam.io.las_write import write_points

    survey = simulate_survey(load_scene("dense_spruce"), 1, duration_s=200.0)
    tiles = int(np.ceil(n_points / len(survey.gps_time_s)))
    span = np.ptp(survey.xyz_m[:, 0]) + 5.0
    with tempfile.TemporaryDirectory(dir="/tmp") as tmp:
        path = Path(tmp) / "big.laz"
        xyz = np.concatenate([survey.xyz_m + [k * span, 0, 0] for k in range(tiles)]) + survey.origin_m
        times = np.concatenate([survey.gps_time_s + k * 1000.0 for k in range(tiles)])
        t0 = time.perf_counter()
        write_points(path, xyz, gps_time_s=times, crs_wkt=EPSG_3067_WKT)
        print(f"wrote {len(times):,} points ({tiles} tiles) in {time.perf_counter() - t0:.0f} s")
        del xyz, times
        t0 = time.perf_counter()
        fe = run_frontend(path, cfg)
        print(
            f"run_frontend on {fe.points:,} points: {time.perf_counter() - t0:.0f} s "
            f"({len(fe.stems)} stems, {len(fe.observations)} observations)"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", nargs="+", default=["sparse_pine", "dense_spruce", "sloped_mixed"])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=200.0, help="survey length, s")
    ap.add_argument("--dendromatics", default=None, help="python of a venv with dendromatics installed")
    ap.add_argument("--dendromatics-timeout", type=float, default=1200.0)
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    ap.add_argument("--big", type=int, default=0, help="also time a streamed LAZ of this many points")
    args = ap.parse_args()
    cfg = Config()
    rows = []
    for name in args.scenes:
        rows.append(bench_scene(name, args.seed, args.duration, cfg, args.dendromatics, args.dendromatics_timeout))
        print(f"  {name}: simulated in {rows[-1]['simulate_s']:.0f} s", file=sys.stderr)
    print(
        f"forestslam front-end, seed {args.seed}, {args.duration:.0f} s surveys "
        f"(stems: DBH >= 10 cm and >= 30 % arc seen; matches within {MATCH_M} m)\n"
    )
    print_table(rows)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    if args.big:
        print()
        bench_big(args.big, cfg)


if __name__ == "__main__":
    main()
