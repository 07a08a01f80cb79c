"""Correction benchmark against the simulator's truth (run on demand, not a test).

  .venv/bin/python bench/bench_correct.py [--scenes sparse_pine,sloped_mixed,dense_spruce] [--seeds 1,2]
                                          [--duration 180] [--config F] [--open-sigma-xy 0.005]
                                          [--control 4 [--control-noise 0.01]]

Per scene it simulates a survey, runs `correct` on its files, and prints, before and after:
- mean absolute stem-position error at 1.3 m (detected stems matched one-to-one to reference, 0.5 m gate);
- horizontal trajectory RMSE over the stretch where stems are in view (platform inside the plot);
- radial RMS of double stems' points about their true surface, and the truth cloud's for comparison;
  "own": the same after moving each tree's true surface by the one horizontal shift that fits its
  corrected points best, i.e. whether the passes make one sharp circle wherever the block now stands;
- the absolute error budget: the input's own horizontal error where its GNSS is open (reported
  1-sigma <= 5 cm: the only absolute information the survey holds), the corrected stand's common
  offset (mean error inside the plot) and the stem error once the mean stem offset is removed;
- the largest step of the correction between consecutive 200 Hz samples; constrained fraction; timings.

With ``--control N``, N reference stems of DBH >= 15 cm spread over the plot (farthest-point order from
its south-west corner) are given to `correct` as control stems, their positions disturbed by
``--control-noise`` (1-sigma per axis, as a total station or open-sky GNSS survey would be); every stem
error is then measured on the other reference stems only, and ``control_tied`` says how many were tied.
"""

from __future__ import annotations

import argparse
import dataclasses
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


def stem_error(stems_xy, ref_xy, ref_dbh, relative=False):
    """Mean stem-position error, matched, eligible; ``relative``: after removing the mean offset."""
    big = ref_dbh >= 0.10
    r, c = match(stems_xy, ref_xy[big])
    d = stems_xy[r] - ref_xy[big][c]
    if relative and len(d):
        d = d - d.mean(axis=0)
    err = np.hypot(*d.T)
    return float(err.mean()) if len(err) else float("nan"), len(r), int(big.sum())


def print_row(rows: list[dict]) -> None:
    """The newest row of a benchmark table, after the header when it is the first."""
    r = rows[-1]
    if len(rows) == 1:
        print(" | ".join(r), flush=True)
    print(" | ".join(f"{v:.4f}" if isinstance(v, float) else f"{v:,}" if isinstance(v, int) else str(v)
                     for v in r.values()), flush=True)


def pick_control(xy: np.ndarray, dbh: np.ndarray, n: int) -> np.ndarray:
    """Rows of n reference stems (DBH >= 15 cm) spread over the plot: farthest-point order from the
    stem nearest the plot's south-west corner, as a surveyor would spread control trees."""
    big = np.flatnonzero(dbh >= 0.15)
    chosen = [int(big[np.argmin(np.hypot(*(xy[big] - xy[big].min(axis=0)).T))])]
    while len(chosen) < min(n, len(big)):
        chosen.append(int(big[np.argmax(cdist(xy[big], xy[chosen]).min(axis=1))]))
    return np.array(chosen, int)


def control_stems(reference: dict, origin_m: np.ndarray, n: int, noise_m: float, seed: int,
                  folder: Path) -> tuple[np.ndarray, Path | None]:
    """Rows of the reference used as control stems and their table in ``folder`` (none when n is 0)."""
    if not n:
        return np.empty(0, int), None
    world = np.column_stack([reference["x"], reference["y"]]) + origin_m[:2]
    rows = pick_control(world, reference["dbh"], n)
    return rows, write_control(folder / "control.csv", reference["id"][rows], world[rows], reference["dbh"][rows],
                               noise_m, seed)


def reference_without(reference: dict, rows: np.ndarray, shift_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reference xy (in the results' frame: minus ``shift_m``) and DBH of every stem but ``rows``."""
    others = np.setdiff1d(np.arange(len(reference["x"])), rows)
    return np.column_stack([reference["x"], reference["y"]])[others] - shift_m[:2], reference["dbh"][others]


def write_control(path: Path, ids, world_xy: np.ndarray, dbh: np.ndarray, noise_m: float, seed: int) -> Path:
    """A control table (world metres) of the given stems, positions disturbed by noise_m per axis."""
    xy = world_xy + np.random.default_rng(10_000 + seed).normal(0, noise_m, world_xy.shape)
    with open(path, "w") as f:
        f.write("id,x,y,dbh\n")
        for i, (x, y), d in zip(ids, xy, dbh):
            f.write(f"{i},{x:.3f},{y:.3f},{d:.4f}\n")
    return path


def radial_rms(stand, tree_of, points, own_shift=False, reach_m=0.15):
    """RMS distance of stem points from their tree's true surface; ``own_shift``: after moving each
    tree's points by the horizontal shift (within ``reach_m``) that fits them best: a coarse-to-fine
    grid, since bark relief and partial arcs make the cost too rough for Gauss-Newton."""
    p = points.copy()
    if own_shift:
        trees, inv = np.unique(tree_of, return_inverse=True)
        best = np.zeros((len(trees), 2))
        for step in (reach_m / 3, reach_m / 15, reach_m / 75):
            offsets = step * np.array([(i, j) for i in range(-3, 4) for j in range(-3, 4)], dtype=float)
            cost = np.empty((len(offsets), len(trees)))
            for k, o in enumerate(offsets):
                q = p.copy()
                q[:, :2] += (best + o)[inv]
                cost[k] = np.bincount(inv, stem_surface_residual_m(stand, tree_of, q) ** 2, len(trees))
            best = best + offsets[np.argmin(cost, axis=0)]
        p[:, :2] += best[inv]
    return float(np.sqrt(np.mean(stem_surface_residual_m(stand, tree_of, p) ** 2)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="sparse_pine,sloped_mixed,dense_spruce")
    ap.add_argument("--seeds", default="1", help="comma-separated simulator seeds, one row per scene and seed")
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--config", default=None)
    ap.add_argument("--open-sigma-xy", type=float, default=None, metavar="M",
                    help="replace the scenes' open-road GNSS 1-sigma (m): the survey's only absolute reference; "
                         "with the same seed every other error is the same, so this isolates its share")
    ap.add_argument("--control", type=int, default=0, metavar="N",
                    help="give N surveyed reference stems to correct as control stems (errors measured on the others)")
    ap.add_argument("--control-noise", type=float, default=0.01, metavar="M",
                    help="1-sigma per axis of the control stems' surveyed positions (m)")
    args = ap.parse_args()
    cfg = load_config(args.config)
    rows = []
    for name, seed in [(n, int(k)) for k in args.seeds.split(",") for n in args.scenes.split(",")]:
        t0 = time.perf_counter()
        scene = load_scene(name)
        if args.open_sigma_xy is not None:
            scene = dataclasses.replace(scene, gnss=dataclasses.replace(scene.gnss, open_sigma_xy_m=args.open_sigma_xy))
        survey = simulate_survey(scene, seed, duration_s=args.duration)
        t_sim = time.perf_counter() - t0
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            save_survey(tmp, survey)
            (tmp / "out").mkdir()
            control, control_path = control_stems(survey.reference, survey.origin_m, args.control,
                                                  args.control_noise, seed, tmp)
            t1 = time.perf_counter()
            res = correct(tmp / "survey.laz", tmp / "trajectory.csv", tmp / "out", cfg, control_path=control_path)
            t_corr = time.perf_counter() - t1
        # Both results live around the LAS default origin; the survey around its plot corner.
        shift = res.frontend.origin_m - survey.origin_m
        ref_xy, ref_dbh = reference_without(survey.reference, control, shift)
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
        block = float(np.hypot(*(res.corrected_trajectory.xyz_m - truth_local)[inside, :2].mean(axis=0)))
        sig = res.input_trajectory.sigma_xyz_m
        open_sky = sig[:, 0] <= 0.05 if sig is not None else np.zeros(len(inside), bool)
        e_open = np.hypot(*(res.input_trajectory.xyz_m - truth_local)[open_sky, :2].T)
        open_err = float(np.sqrt(np.mean(e_open ** 2))) if open_sky.any() else float("nan")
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
        p_true = survey.true_xyz_m(idx)
        rms_true, rms_in, rms_cor = (radial_rms(survey.stand, tree_of, p) for p in (p_true, survey.xyz_m[idx], p_cor))
        own_true, own_cor = (radial_rms(survey.stand, tree_of, p, own_shift=True) for p in (p_true, p_cor))
        step = float(np.max(np.linalg.norm(np.diff(res.corrected_trajectory.xyz_m - res.input_trajectory.xyz_m,
                                                   axis=0), axis=1)))
        rep = res.report()
        rows.append(dict(scene=name, seed=seed, points=survey.summary["points"], duration_s=survey.summary["duration_s"],
                         stem_err_before_m=before[0], stem_err_after_m=after[0], matched=f"{after[1]}/{after[2]}",
                         stem_err_relative_after_m=stem_error(res.stems.xy_m, ref_xy, ref_dbh, relative=True)[0],
                         open_gnss_err_m=open_err, stand_offset_after_m=block,
                         traj_rmse_before_m=rmse_in, traj_rmse_after_m=rmse_out,
                         reduction_pct=100 * (1 - rmse_out / rmse_in),
                         radial_rms_true_m=rms_true, radial_rms_before_m=rms_in, radial_rms_after_m=rms_cor,
                         radial_rms_own_true_m=own_true, radial_rms_own_after_m=own_cor,
                         max_step_m=step, constrained=rep["constrained_fraction"],
                         landmarks=rep["rounds"][-1]["association"]["landmarks"],
                         control_tied=(rep["control"] or {}).get("tied", 0),
                         sim_s=t_sim, correct_s=t_corr))
        print_row(rows)


if __name__ == "__main__":
    main()
