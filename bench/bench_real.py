"""Correction benchmark on real forest geometry, re-simulated (run on demand, not a test).

  .venv/bin/python bench/bench_real.py [--clouds treeiso_lpine1,spanner_ftvalley_sparse,treels_pine_plot]
                                       [--seeds 1,2] [--config F] [--data /work/shared/data/real]

Each real cloud (no trajectory, no times) is taken as the true world and surveyed again
(:func:`forestslam.simulate.real.resimulate`: lanes along x, a 2-D profiler with occlusion, a GNSS-IMU
error growing under the canopy, 20 s of open road at both ends); the files are saved to a temporary
folder and `forestslam.correct` runs on them. One row per cloud and seed:

- points, duration_s: of the re-simulated survey;
- ref_stems: reference stems with DBH >= 10 cm, i.e. those forestslam's front-end finds in the TRUE kept
  points (the clouds ship no tree list; see `reference_stems`);
- stem_err_before_m / after_m: mean horizontal distance of the stems detected in the erroneous cloud
  (before) and after the correction, each matched one-to-one to the reference within 0.5 m
  (the report's own match_stems, through bench_correct.stem_error); matched_before / matched_after: how many;
- stem_err_rel_after_m: the same after removing the mean offset of the matched stems (how sharp the
  corrected stand is, whatever its absolute position);
- traj_rmse_before_m / after_m: horizontal trajectory RMSE over the samples where the platform is on a
  lane within the cloud's x extent (stems in view); reduction_pct = 1 - after / before;
- stand_offset_after_m: the norm of the mean corrected trajectory error there (the common offset stems
  cannot see, held only by the open-road GNSS);
- max_step_m: the correction's largest change between consecutive 200 Hz samples;
- landmarks, constrained: stems tied across passes in the last round, and the constrained fraction;
- control_tied: with ``--control N``, how many of the N control stems were tied (errors are then
  measured on the other reference stems);
- resim_s, correct_s: wall time of the re-simulation and of `correct` (writing included).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from forestslam.config import load_config
from forestslam.io.las_read import read_points
from forestslam.pipeline import correct
from forestslam.simulate.real import ResimulationParams, resimulate, save_resimulated

# The short-scene matching (bench/ is on sys.path when this runs).
from bench_correct import control_stems, print_row, reference_without, stem_error

CLOUDS = {
    "treeiso_lpine1": "treeiso_lpine1/LPine1_demo.laz",
    "spanner_ftvalley_sparse": "spanner_ftvalley/MLSSparseCloud_xyzOnly.laz",
    "spanner_ftvalley_clip": "spanner_ftvalley/MLS_Clip.laz",
    "treels_pine_plot": "treels_pine_plot/pine_plot.laz",
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--clouds",
        default="treeiso_lpine1,spanner_ftvalley_sparse,treels_pine_plot",
        help=f"comma-separated, of {', '.join(CLOUDS)}",
    )
    ap.add_argument("--seeds", default="1,2", help="comma-separated re-simulation seeds, one row per cloud and seed")
    ap.add_argument("--config", default=None, help="correction config TOML (default: the built-in defaults)")
    ap.add_argument("--data", default="/work/shared/data/real", help="folder of the real clouds")
    ap.add_argument(
        "--control",
        type=int,
        default=0,
        metavar="N",
        help="give N reference stems (DBH >= 15 cm, spread) to correct as control stems; errors on the others",
    )
    ap.add_argument("--control-noise", type=float, default=0.01, metavar="M", help="their survey noise, m per axis")
    args = ap.parse_args()
    cfg = load_config(args.config)
    params = ResimulationParams()
    rows = []
    for name in args.clouds.split(","):
        xyz = read_points(Path(args.data) / CLOUDS[name], gps_time=False).xyz_m
        for seed in (int(k) for k in args.seeds.split(",")):
            t0 = time.perf_counter()
            survey = resimulate(xyz, seed, params)
            t_sim = time.perf_counter() - t0
            with tempfile.TemporaryDirectory() as tmp:
                tmp = Path(tmp)
                save_resimulated(tmp, survey)
                control, control_path = control_stems(
                    survey.reference, survey.origin_m, args.control, args.control_noise, seed, tmp
                )
                (tmp / "out").mkdir()
                t1 = time.perf_counter()
                res = correct(tmp / "survey.laz", tmp / "trajectory.csv", tmp / "out", cfg, control_path=control_path)
                t_corr = time.perf_counter() - t1
            # The results live around the LAS default origin; the survey around its own.
            shift = res.frontend.origin_m - survey.origin_m
            ref_xy, ref_dbh = reference_without(survey.reference, control, shift)
            before = stem_error(res.frontend.stems.xy_m, ref_xy, ref_dbh)
            after = stem_error(res.stems.xy_m, ref_xy, ref_dbh)
            over = survey.over_cloud()
            truth_local = survey.truth.xyz_m - shift
            e_in = (res.input_trajectory.xyz_m - truth_local)[over, :2]
            e_out = (res.corrected_trajectory.xyz_m - truth_local)[over, :2]
            rmse_in = float(np.sqrt(np.mean(np.sum(e_in**2, axis=1))))
            rmse_out = float(np.sqrt(np.mean(np.sum(e_out**2, axis=1))))
            step = float(
                np.max(
                    np.linalg.norm(np.diff(res.corrected_trajectory.xyz_m - res.input_trajectory.xyz_m, axis=0), axis=1)
                )
            )
            rep = res.report()
            rows.append(
                dict(
                    cloud=name,
                    seed=seed,
                    points=survey.summary["points"],
                    duration_s=survey.summary["duration_s"],
                    ref_stems=before[2],
                    stem_err_before_m=before[0],
                    stem_err_after_m=after[0],
                    matched_before=before[1],
                    matched_after=after[1],
                    stem_err_rel_after_m=stem_error(res.stems.xy_m, ref_xy, ref_dbh, relative=True)[0],
                    traj_rmse_before_m=rmse_in,
                    traj_rmse_after_m=rmse_out,
                    reduction_pct=100 * (1 - rmse_out / rmse_in),
                    stand_offset_after_m=float(np.hypot(*e_out.mean(axis=0))),
                    max_step_m=step,
                    landmarks=rep["rounds"][-1]["association"]["landmarks"],
                    control_tied=(rep["control"] or {}).get("tied", 0),
                    constrained=rep["constrained_fraction"],
                    resim_s=t_sim,
                    correct_s=t_corr,
                )
            )
            print_row(rows)


if __name__ == "__main__":
    main()
