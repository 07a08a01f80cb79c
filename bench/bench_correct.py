"""Correction benchmark against the simulator's truth (run on demand, not a test).

  .venv/bin/python bench/bench_correct.py [--scenes sparse_pine,sloped_mixed,dense_spruce] [--seed 1]
                                          [--duration 180] [--config F]

Per scene it simulates a survey, runs `correct` on its files, and prints, before and after:
- mean absolute stem-position error at 1.3 m (detected stems matched one-to-one to reference, 0.5 m gate);
- horizontal trajectory RMSE over the stretch where stems are in view (platform inside the plot);
- radial RMS of double stems' points about their true surface, and the truth cloud's for comparison;
- the largest step of the correction between consecutive 200 Hz samples; constrained fraction; timings.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from forestslam.config import load_config
from forestslam.correction import correct
from forestslam.pose import reproject_points
from forestslam.simulate import load_scene, save_survey, simulate_survey, stem_passes
from forestslam.simulate.forest import stem_surface_residual_m


def match(det_xy, ref_xy, gate=0.5):
    if len(det_xy) == 0:
        return np.empty(0, int), np.empty(0, int)
    d = cdist(det_xy, ref_xy)
    r, c = linear_sum_assignment(np.where(d < gate, d, 1e6))
    ok = d[r, c] < gate
    return r[ok], c[ok]


def stem_error(stems_xy, ref_xy, ref_dbh):
    big = ref_dbh >= 0.10
    r, c = match(stems_xy, ref_xy[big])
    err = np.hypot(*(stems_xy[r] - ref_xy[big][c]).T)
    return float(err.mean()) if len(err) else float("nan"), len(r), int(big.sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="sparse_pine,sloped_mixed,dense_spruce")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--config", default=None)
    args = ap.parse_args()
    cfg = load_config(args.config)
    rows = []
    for name in args.scenes.split(","):
        t0 = time.perf_counter()
        survey = simulate_survey(load_scene(name), args.seed, duration_s=args.duration)
        t_sim = time.perf_counter() - t0
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            save_survey(tmp, survey)
            (tmp / "out").mkdir()
            t1 = time.perf_counter()
            res = correct(tmp / "survey.laz", tmp / "trajectory.csv", tmp / "out", cfg)
            t_corr = time.perf_counter() - t1
        # Both results live around the LAS default origin; the survey around its plot corner.
        shift = res.frontend.origin_m - survey.origin_m
        ref_xy = np.column_stack([survey.reference["x"], survey.reference["y"]]) - shift[:2]
        ref_dbh = survey.reference["dbh"]
        before = stem_error(res.frontend.stems.xy_m, ref_xy, ref_dbh)
        after = stem_error(res.stems.xy_m, ref_xy, ref_dbh)
        # Trajectory error where the platform is inside the plot (stems in view).
        truth = survey.truth
        inside = ((truth.xyz_m[:, 0] >= 0) & (truth.xyz_m[:, 0] <= survey.scene.plot.size_x_m)
                  & (truth.xyz_m[:, 1] >= 0) & (truth.xyz_m[:, 1] <= survey.scene.plot.size_y_m))
        truth_local = truth.xyz_m - shift
        e_in = np.hypot(*(res.input_trajectory.xyz_m - truth_local)[inside, :2].T)
        e_out = np.hypot(*(res.corrected_trajectory.xyz_m - truth_local)[inside, :2].T)
        rmse_in, rmse_out = float(np.sqrt(np.mean(e_in ** 2))), float(np.sqrt(np.mean(e_out ** 2)))
        # Double stems: radial RMS about the true surface, corrected vs truth-georeferenced.
        passes = stem_passes(survey)
        trees = {}
        for tree, idx in passes:
            trees.setdefault(tree, []).append(idx)
        idx = np.concatenate([np.concatenate(v) for v in trees.values() if len(v) >= 2])
        tree_of = np.concatenate([np.full(sum(len(i) for i in v), t) for t, v in trees.items() if len(v) >= 2])
        t_pts = survey.gps_time_s[idx]
        nav_local = res.input_trajectory
        p_err_local = survey.xyz_m[idx] - shift
        p_cor = reproject_points(p_err_local, t_pts, nav_local, res.corrected_trajectory) + shift
        rms = lambda p: float(np.sqrt(np.mean(stem_surface_residual_m(survey.stand, tree_of, p) ** 2)))
        rms_true, rms_in, rms_cor = rms(survey.true_xyz_m(idx)), rms(survey.xyz_m[idx]), rms(p_cor)
        step = float(np.max(np.linalg.norm(np.diff(res.corrected_trajectory.xyz_m - res.input_trajectory.xyz_m,
                                                   axis=0), axis=1)))
        rep = res.report()
        rows.append(dict(scene=name, points=survey.summary["points"], duration_s=survey.summary["duration_s"],
                         stem_err_before_m=before[0], stem_err_after_m=after[0], matched=f"{after[1]}/{after[2]}",
                         traj_rmse_before_m=rmse_in, traj_rmse_after_m=rmse_out,
                         reduction_pct=100 * (1 - rmse_out / rmse_in),
                         radial_rms_true_m=rms_true, radial_rms_before_m=rms_in, radial_rms_after_m=rms_cor,
                         max_step_m=step, constrained=rep["constrained_fraction"],
                         landmarks=rep["rounds"][-1]["association"]["landmarks"],
                         sim_s=t_sim, correct_s=t_corr))
        r = rows[-1]
        if len(rows) == 1:
            print(" | ".join(r), flush=True)
        print(" | ".join(f"{v:.4f}" if isinstance(v, float) else f"{v:,}" if isinstance(v, int) else str(v)
                         for v in r.values()), flush=True)


if __name__ == "__main__":
    main()
