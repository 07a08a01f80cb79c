"""Correction benchmark against the simulator's truth: issue 13's targets over scene × scanner × seed
(run on demand, not a test).

  .venv/bin/python bench/bench_correct.py [--scenes sparse_pine,sloped_mixed,dense_spruce]
                                          [--scanners profiler,tilted_profiler,backpack_spinning] [--seeds 1,2,3]
                                          [--duration 180] [--config F] [--open-sigma-xy 0.005]
                                          [--control 4 [--control-noise 0.01]] [--truth-in]
                                          [--out bench/results/bench_correct.md]

Per scene, scanner and seed it simulates a survey, runs `correct` on its files and prints a row; at the
end of every row it (re)writes the Markdown table (``--out``, default bench/results/bench_correct.md:
the command, date, config and code version, one row per scene × scanner × seed, how many rows meet each
target) and the same rows as JSON next to it (same name, ``.json``).

Scanners: ``forestslam.simulate.with_scanner(scene, name)`` with its presets (configs/scanners/) when it
is importable; otherwise ``profiler`` is the scene as it is, ``tilted_profiler`` the scene's profiler
mounted at yaw -25°, pitch 10°, and ``backpack_spinning`` is skipped with a note.

Everything is measured against the simulator's truth. "In the stand": samples whose TRUE platform
position lies inside the plot (stems in view). "Open sky": samples whose reported horizontal 1-sigma
(√((σx²+σy²)/2), as `correct` computes it) is <= 5 cm. "Open sky holds both ends": the survey has
open-sky samples before its first and after its last in-stand sample. Stems: detected stems matched
one-to-one (``forestslam.report.metrics.match_stems``, the report's own matching, 0.5 m gate) to the
reference stems of DBH >= 10 cm, at 1.3 m.

Target columns (target in brackets; ``pass`` lists the failed ones, or "ok"):
- rel_stem_err_m: mean distance of the matched corrected stems from their reference after a 2-D rigid
  least-squares fit (rotation + translation, no scale; Kabsch) of the corrected stems onto the
  reference, i.e. with the stand's common shift and turn removed [<= 0.010 m; dense_spruce <= 0.015 m];
- abs_stem_err_m: mean stem error, no alignment [<= 0.020 m, judged only where open sky holds both
  ends; ``abs_heading_targets`` says "n/a (open sky does not hold both ends)" otherwise];
- heading_rms_canopy_in_deg / heading_rms_canopy_deg: RMS yaw error (wrapped to ±180°) of the input /
  the corrected trajectory in the stand [corrected <= 0.02°, judged only where open sky holds both ends];
- open_sky_in_m / open_sky_out_m: horizontal RMSE on open-sky samples, input / corrected [out <= in + 3 mm];
- stand_rmse_in_m / stand_rmse_out_m / reduction_pct: horizontal RMSE in the stand, input / corrected,
  and 100·(1 - out/in) [>= 90 %];
- open_sky_mean_err_m: norm of the mean horizontal error of the INPUT on open-sky samples: how far the
  open-sky GNSS itself places the survey (its error is correlated over tens of seconds, so a short road
  does not average it out); no estimator that trusts the open sky places the stand much better;
- stand_offset_m: norm of the mean horizontal error of the corrected trajectory in the stand (its
  common shift); stand_turn_deg: its mean yaw error there (signed);
- stand_shift_sigma_m, stand_turn_sigma_deg: the posterior 1-sigma of that shift (x/y, or one value
  for both axes) and turn, when `report.json`'s verdict.absolute_reference provides them ("–" otherwise);
  offset_within_2sigma: |mean error x| <= 2σx and |y| <= 2σy; turn_within_2sigma: |turn| <= 2σ
  (yes/no/–) [the fraction of rows with a σ that are within 2σ >= 90 %: a target over rows, not per row].
Also: stem_err_before_m (the input cloud's stems), stem_err_relative_after_m (the corrected stems with
only their mean offset removed), matched, landmarks, observations (used/found in the last round),
control_tied, radial RMS of double stems' points about their true surface (truth cloud, input,
corrected; "own": after moving each tree's surface by the one horizontal shift that fits it best),
max_step_m (largest change of the correction between consecutive 200 Hz samples), constrained,
points, duration_s, sim_s, correct_s.

With ``--control N``, N reference stems of DBH >= 15 cm spread over the plot (farthest-point order from
its south-west corner) are given to `correct` as control stems, their positions disturbed by
``--control-noise`` (1-sigma per axis, as a total station or open-sky GNSS survey would be); every stem
error is then measured on the other reference stems only, and ``control_tied`` says how many were tied.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.distance import cdist

from forestslam.config import load_config
from forestslam.geometry.pose import Trajectory, reproject_points
from forestslam.pipeline import correct
from forestslam.report.metrics import match_stems
from forestslam.simulate import load_scene, save_survey, simulate_survey, stem_passes
from forestslam.simulate.forest import stem_surface_residual_m

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "bench" / "results" / "bench_correct.md"
SCANNERS = ("profiler", "tilted_profiler", "backpack_spinning")
OPEN_SKY_SIGMA_M = 0.05
NOT_HELD = "n/a (open sky does not hold both ends)"

# Issue 13's targets: name, what it asks (for the summary), and whether it is judged per row.
TARGETS = {
    "rel_stem": "rel_stem_err_m <= 0.010 m (dense_spruce <= 0.015 m)",
    "abs_stem": "abs_stem_err_m <= 0.020 m, where open sky holds both ends",
    "heading": "heading_rms_canopy_deg <= 0.02 deg, where open sky holds both ends",
    "open_sky": "open_sky_out_m <= open_sky_in_m + 0.003 m",
    "reduction": "reduction_pct >= 90 %",
}


# --- stems -------------------------------------------------------------------------------------


def rigid_fit_2d(src_xy: np.ndarray, dst_xy: np.ndarray) -> tuple[float, np.ndarray]:
    """Rotation angle (rad) and translation (2,) of the least-squares rigid map src -> dst, no scale
    (Kabsch in 2-D: the angle has a closed form, no reflection can arise)."""
    cs, cd = src_xy.mean(axis=0), dst_xy.mean(axis=0)
    a, b = src_xy - cs, dst_xy - cd
    angle = math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])), float(np.sum(a * b)))
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    return angle, cd - rot @ cs


def stem_error(stems_xy, ref_xy, ref_dbh, relative=False, rigid=False):
    """Mean stem-position error, matched, eligible (DBH >= 10 cm), and (matched, eligible) counts.
    ``relative``: after removing the mean offset; ``rigid``: after the 2-D rigid fit of the matched
    stems onto the reference (the common shift and turn removed)."""
    big = ref_dbh >= 0.10
    m = match_stems(stems_xy, ref_xy[big], gate_m=0.5)
    r, c = m.detected, m.reference
    det, ref = stems_xy[r], ref_xy[big][c]
    if rigid and len(r) >= 2:
        angle, shift = rigid_fit_2d(det, ref)
        rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
        det = det @ rot.T + shift
    d = det - ref
    if relative and len(d):
        d = d - d.mean(axis=0)
    err = np.hypot(*d.T)
    return float(err.mean()) if len(err) else float("nan"), len(r), int(big.sum())


# --- table output ------------------------------------------------------------------------------


def format_value(v) -> str:
    """A cell: floats to 4 decimals, ints with thousands separators, lists as a/b, None as –."""
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.4f}"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, (list, tuple)):
        return "/".join(format_value(x) for x in v)
    return str(v)


def print_row(rows: list[dict]) -> None:
    """The newest row of a benchmark table, after the header when it is the first."""
    r = rows[-1]
    if len(rows) == 1:
        print(" | ".join(r), flush=True)
    print(" | ".join(format_value(v) for v in r.values()), flush=True)


# --- control stems -----------------------------------------------------------------------------


def pick_control(xy: np.ndarray, dbh: np.ndarray, n: int) -> np.ndarray:
    """Rows of n reference stems (DBH >= 15 cm) spread over the plot: farthest-point order from the
    stem nearest the plot's south-west corner, as a surveyor would spread control trees."""
    big = np.flatnonzero(dbh >= 0.15)
    chosen = [int(big[np.argmin(np.hypot(*(xy[big] - xy[big].min(axis=0)).T))])]
    while len(chosen) < min(n, len(big)):
        chosen.append(int(big[np.argmax(cdist(xy[big], xy[chosen]).min(axis=1))]))
    return np.array(chosen, int)


def control_stems(
    reference: dict, origin_m: np.ndarray, n: int, noise_m: float, seed: int, folder: Path
) -> tuple[np.ndarray, Path | None]:
    """Rows of the reference used as control stems and their table in ``folder`` (none when n is 0)."""
    if not n:
        return np.empty(0, int), None
    world = np.column_stack([reference["x"], reference["y"]]) + origin_m[:2]
    rows = pick_control(world, reference["dbh"], n)
    return rows, write_control(
        folder / "control.csv", reference["id"][rows], world[rows], reference["dbh"][rows], noise_m, seed
    )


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


# --- double stems ------------------------------------------------------------------------------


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


def double_stem_rms(survey, res, shift: np.ndarray) -> dict:
    """Radial RMS of double stems' points about their true surface: truth cloud, input, corrected,
    and the truth cloud's and the corrected cloud's after each tree's best own shift."""
    trees: dict = {}
    for tree, idx in stem_passes(survey):
        trees.setdefault(tree, []).append(idx)
    idx = np.concatenate([np.concatenate(v) for v in trees.values() if len(v) >= 2])
    tree_of = np.concatenate([np.full(sum(len(i) for i in v), t) for t, v in trees.items() if len(v) >= 2])
    p_cor = (
        reproject_points(
            survey.xyz_m[idx] - shift, survey.gps_time_s[idx], res.input_trajectory, res.corrected_trajectory
        )
        + shift
    )
    p_true = survey.true_xyz_m(idx)
    rms_true, rms_in, rms_cor = (radial_rms(survey.stand, tree_of, p) for p in (p_true, survey.xyz_m[idx], p_cor))
    own_true, own_cor = (radial_rms(survey.stand, tree_of, p, own_shift=True) for p in (p_true, p_cor))
    return dict(
        radial_rms_true_m=rms_true,
        radial_rms_before_m=rms_in,
        radial_rms_after_m=rms_cor,
        radial_rms_own_true_m=own_true,
        radial_rms_own_after_m=own_cor,
    )


# --- scanners ----------------------------------------------------------------------------------


def scanner_presets():
    """(with_scanner, scanner_names) from forestslam.simulate, or None until they exist."""
    try:
        from forestslam.simulate import scanner_names, with_scanner
    except ImportError:
        return None
    return with_scanner, scanner_names


def scene_with_scanner(scene, name: str):
    """The scene surveyed with scanner ``name``, or None where no preset (nor fallback) exists."""
    presets = scanner_presets()
    if presets is not None:
        return presets[0](scene, name)
    if name == "profiler":
        return scene
    if name == "tilted_profiler":
        return dataclasses.replace(
            scene, scanner=dataclasses.replace(scene.scanner, mount_yaw_deg=-25.0, mount_pitch_deg=10.0)
        )
    return None


# --- one run -----------------------------------------------------------------------------------


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(a**2))) if len(a) else float("nan")


def _wrap_deg(a: np.ndarray) -> np.ndarray:
    return (a + 180.0) % 360.0 - 180.0


def _within_2sigma(error: np.ndarray, sigma) -> str | None:
    """'yes'/'no' when a σ is given (a float for every axis, or one per axis), else None."""
    if sigma is None:
        return None
    s = np.broadcast_to(np.asarray(sigma, dtype=float), np.shape(error))
    return "yes" if bool(np.all(np.abs(error) <= 2 * s)) else "no"


def truth_in(survey):
    """The survey as a perfect GNSS-IMU would deliver it: the cloud georeferenced with the truth, the
    truth as trajectory (with the navigation's reported 1-σ). What `correct` changes then is its own bias."""
    truth, nav = survey.truth, survey.navigation
    perfect = Trajectory(
        truth.time_s, truth.xyz_m, truth.rotations.as_quat(), truth.origin_m, nav.sigma_xyz_m, nav.sigma_rpy_deg
    )
    return dataclasses.replace(survey, xyz_m=survey.true_xyz_m(), navigation=perfect)


def measure(name: str, scanner: str, scene, seed: int, args, cfg) -> dict:
    """Simulate, correct and measure one scene × scanner × seed: one row of the table."""
    t0 = time.perf_counter()
    if args.open_sigma_xy is not None:
        scene = dataclasses.replace(scene, gnss=dataclasses.replace(scene.gnss, open_sigma_xy_m=args.open_sigma_xy))
    survey = simulate_survey(scene, seed, duration_s=args.duration)
    if args.truth_in:
        survey = truth_in(survey)
    t_sim = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        save_survey(tmp, survey)
        (tmp / "out").mkdir()
        control, control_path = control_stems(
            survey.reference, survey.origin_m, args.control, args.control_noise, seed, tmp
        )
        t1 = time.perf_counter()
        res = correct(tmp / "survey.laz", tmp / "trajectory.csv", tmp / "out", cfg, control_path=control_path)
        t_corr = time.perf_counter() - t1
    rep = res.report()
    # Both results live around the LAS default origin; the survey around its plot corner.
    shift = res.frontend.origin_m - survey.origin_m
    ref_xy, ref_dbh = reference_without(survey.reference, control, shift)
    before = stem_error(res.frontend.stems.xy_m, ref_xy, ref_dbh)
    after = stem_error(res.stems.xy_m, ref_xy, ref_dbh)
    rel = stem_error(res.stems.xy_m, ref_xy, ref_dbh, rigid=True)
    # In the stand: the platform's true position inside the plot (stems in view).
    truth, nav, cor = survey.truth, res.input_trajectory, res.corrected_trajectory
    inside = (
        (truth.xyz_m[:, 0] >= 0)
        & (truth.xyz_m[:, 0] <= survey.scene.plot.size_x_m)
        & (truth.xyz_m[:, 1] >= 0)
        & (truth.xyz_m[:, 1] <= survey.scene.plot.size_y_m)
    )
    truth_local = truth.xyz_m - shift
    err_in = (nav.xyz_m - truth_local)[:, :2]
    err_out = (cor.xyz_m - truth_local)[:, :2]
    yaw_in = _wrap_deg(nav.rpy_deg[:, 2] - truth.rpy_deg[:, 2])
    yaw_out = _wrap_deg(cor.rpy_deg[:, 2] - truth.rpy_deg[:, 2])
    rmse_in, rmse_out = _rms(np.hypot(*err_in[inside].T)), _rms(np.hypot(*err_out[inside].T))
    # Open sky: the reported horizontal 1-σ as `correct` computes it; does it hold both ends of the stand?
    sig = nav.sigma_xyz_m
    open_sky = (
        np.hypot(sig[:, 0], sig[:, 1]) / np.sqrt(2) <= OPEN_SKY_SIGMA_M
        if sig is not None
        else np.zeros(len(inside), bool)
    )
    stand_idx = np.flatnonzero(inside)
    both_ends = bool(len(stand_idx) and open_sky[: stand_idx[0]].any() and open_sky[stand_idx[-1] + 1 :].any())
    # The corrected stand's common shift and turn, and the 1-σ the correction reports for them.
    offset = err_out[inside].mean(axis=0)
    turn = float(yaw_out[inside].mean())
    absolute = (rep.get("verdict") or {}).get("absolute_reference") or {}
    shift_sigma, turn_sigma = absolute.get("stand_shift_sigma_m"), absolute.get("stand_turn_sigma_deg")
    obs = rep["observations"]
    step = float(np.max(np.linalg.norm(np.diff(cor.xyz_m - nav.xyz_m, axis=0), axis=1)))
    row = dict(
        scene=name,
        scanner=scanner,
        seed=seed,
        **{"pass": ""},
        rel_stem_err_m=rel[0],
        abs_stem_err_m=after[0],
        abs_heading_targets="judged" if both_ends else NOT_HELD,
        heading_rms_canopy_in_deg=_rms(yaw_in[inside]),
        heading_rms_canopy_deg=_rms(yaw_out[inside]),
        open_sky_in_m=_rms(np.hypot(*err_in[open_sky].T)),
        open_sky_out_m=_rms(np.hypot(*err_out[open_sky].T)),
        stand_rmse_in_m=rmse_in,
        stand_rmse_out_m=rmse_out,
        reduction_pct=100 * (1 - rmse_out / rmse_in),
        open_sky_mean_err_m=float(np.hypot(*err_in[open_sky].mean(axis=0))) if open_sky.any() else float("nan"),
        stand_offset_m=float(np.hypot(*offset)),
        stand_turn_deg=turn,
        stand_shift_sigma_m=shift_sigma,
        stand_turn_sigma_deg=turn_sigma,
        offset_within_2sigma=_within_2sigma(offset, shift_sigma),
        turn_within_2sigma=_within_2sigma(np.array([turn]), turn_sigma),
        stem_err_before_m=before[0],
        stem_err_relative_after_m=stem_error(res.stems.xy_m, ref_xy, ref_dbh, relative=True)[0],
        matched=f"{after[1]}/{after[2]}",
        landmarks=rep["rounds"][-1]["association"]["landmarks"],
        observations=f"{obs.get('used', 0)}/{obs.get('total', 0)}",
        control_tied=(rep["control"] or {}).get("tied", 0),
        **double_stem_rms(survey, res, shift),
        max_step_m=step,
        constrained=rep["constrained_fraction"],
        points=survey.summary["points"],
        duration_s=survey.summary["duration_s"],
        sim_s=t_sim,
        correct_s=t_corr,
    )
    row = {k: _plain(v) for k, v in row.items()}
    failed = [t for t, ok in judge(row).items() if ok is False]
    row["pass"] = ", ".join(failed) if failed else "ok"
    return row


def _plain(v):
    """numpy scalars to Python, so rows print and serialise alike."""
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


def judge(row: dict) -> dict[str, bool | None]:
    """Each target of TARGETS: met (True), missed (False), or not judged (None)."""
    held = row["abs_heading_targets"] == "judged"
    rel_max = 0.015 if row["scene"] == "dense_spruce" else 0.010
    return {
        "rel_stem": row["rel_stem_err_m"] <= rel_max,  # NaN (nothing matched) fails
        "abs_stem": row["abs_stem_err_m"] <= 0.020 if held else None,
        "heading": row["heading_rms_canopy_deg"] <= 0.02 if held else None,
        "open_sky": row["open_sky_out_m"] <= row["open_sky_in_m"] + 0.003,
        "reduction": row["reduction_pct"] >= 90.0,
    }


# --- the results files -------------------------------------------------------------------------


def summary_lines(rows: list[dict]) -> list[str]:
    """How many rows meet each target, and the fraction of stands within 2σ of their reported σ."""
    lines = []
    verdicts = [judge(r) for r in rows]
    for name, text in TARGETS.items():
        judged = [v[name] for v in verdicts if v[name] is not None]
        line = f"{name}: {text}: {sum(judged)} of {len(judged)} rows meet it"
        if len(judged) < len(rows):
            line += f"; {len(rows) - len(judged)} more rows not judged: {NOT_HELD}"
        lines.append(line)
    for col, what in (("offset_within_2sigma", "stand offset"), ("turn_within_2sigma", "stand turn")):
        given = [r[col] for r in rows if r[col] is not None]
        if given:
            k = sum(g == "yes" for g in given)
            lines.append(
                f"{col}: {what} within 2x its reported 1-sigma in {k} of {len(given)} rows "
                f"({100 * k / len(given):.0f} %; target >= 90 %)"
            )
        else:
            lines.append(
                f"{col}: the correction's report gives no posterior 1-sigma of the {what} "
                "(verdict.absolute_reference): not judged"
            )
    lines.append(f"all per-row targets met (pass = ok): {sum(r['pass'] == 'ok' for r in rows)} of {len(rows)} rows")
    return lines


def code_version() -> str:
    """The commit the run used, and whether forestslam/ or configs/ had uncommitted changes."""
    try:
        head = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(REPO), "status", "--porcelain", "--", "forestslam", "configs"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown (no git)"
    return head + (" with uncommitted changes in forestslam/ or configs/" if dirty else "")


def write_results(md_path: Path, rows: list[dict], meta: dict, expected: int) -> None:
    """The Markdown table and its JSON twin (rows, summary, run facts), rewritten after every row."""
    md_path.parent.mkdir(parents=True, exist_ok=True)
    summary = summary_lines(rows)
    lines = [
        f"`{meta['command']}`",
        "",
        f"date: {meta['date']}; config: {meta['config']}; code: {meta['code']}; scanners: {meta['scanners']}",
    ]
    lines += [f"note: {n}" for n in meta["notes"]]
    if len(rows) < expected:
        lines.append(f"in progress: {len(rows)} of {expected} rows")
    lines += ["", "| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(rows[0])]
    lines += ["| " + " | ".join(format_value(v) for v in r.values()) + " |" for r in rows]
    lines += ["", "Targets (issue 13), rows meeting each:", ""] + [f"- {s}" for s in summary]
    md_path.write_text("\n".join(lines) + "\n")

    def finite(v):
        return None if isinstance(v, float) and not math.isfinite(v) else v

    doc = {
        **meta,
        "rows_expected": expected,
        "rows": [{k: finite(v) for k, v in r.items()} for r in rows],
        "summary": summary,
    }
    md_path.with_suffix(".json").write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")


def command_line() -> str:
    """The command as typed from the repository root (the interpreter relative to it)."""
    exe = os.path.relpath(sys.executable, REPO) if sys.executable.startswith(str(REPO)) else sys.executable
    script = os.path.relpath(Path(sys.argv[0]).resolve(), REPO)
    return shlex.join([exe, script, *sys.argv[1:]])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="sparse_pine,sloped_mixed,dense_spruce")
    ap.add_argument(
        "--scanners",
        default=",".join(SCANNERS),
        help="comma-separated scanner presets (forestslam.simulate.with_scanner; fallback until it exists)",
    )
    ap.add_argument("--seeds", default="1,2,3", help="comma-separated simulator seeds")
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--config", default=None)
    ap.add_argument(
        "--open-sigma-xy",
        type=float,
        default=None,
        metavar="M",
        help="replace the scenes' open-road GNSS 1-sigma (m): the survey's only absolute reference; "
        "with the same seed every other error is the same, so this isolates its share",
    )
    ap.add_argument(
        "--truth-in",
        action="store_true",
        help="correct the survey as a perfect GNSS-IMU would deliver it (cloud and trajectory from the "
        "truth, reported 1-sigma kept): every error left is the correction's own bias",
    )
    ap.add_argument(
        "--control",
        type=int,
        default=0,
        metavar="N",
        help="give N surveyed reference stems to correct as control stems (errors measured on the others)",
    )
    ap.add_argument(
        "--control-noise",
        type=float,
        default=0.01,
        metavar="M",
        help="1-sigma per axis of the control stems' surveyed positions (m)",
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=DEFAULT_OUT,
        metavar="PATH",
        help="Markdown table to write, the JSON next to it (.json); default bench/results/bench_correct.md",
    )
    args = ap.parse_args()
    cfg = load_config(args.config)
    scenes = args.scenes.split(",")
    scanners = args.scanners.split(",")
    seeds = [int(k) for k in args.seeds.split(",")]
    presets = scanner_presets()
    notes = []
    if presets is not None:
        unknown = sorted(set(scanners) - set(presets[1]()))
        if unknown:
            ap.error(f"unknown scanner {unknown[0]!r}; presets: {', '.join(presets[1]())}")
        scanner_source = "forestslam.simulate.with_scanner presets (configs/scanners/)"
    else:
        scanner_source = (
            "fallback (forestslam.simulate.with_scanner not available): profiler = the scene's own, "
            "tilted_profiler = mount yaw -25 deg, pitch 10 deg"
        )
        skipped = [s for s in scanners if s not in ("profiler", "tilted_profiler")]
        if skipped:
            notes.append(f"skipped {', '.join(skipped)}: forestslam.simulate.with_scanner is not available yet")
            print(f"note: {notes[-1]}", flush=True)
    meta = dict(
        command=command_line(),
        date=datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        config=args.config or "built-in defaults (= configs/default.toml)",
        code=code_version(),
        scanners=scanner_source,
        notes=notes,
    )
    runs = []
    for name in scenes:
        base = load_scene(name)
        for scanner in scanners:
            scene = scene_with_scanner(base, scanner)
            if scene is not None:
                runs += [(name, scanner, scene, seed) for seed in seeds]
    rows = []
    for name, scanner, scene, seed in runs:
        rows.append(measure(name, scanner, scene, seed, args, cfg))
        print_row(rows)
        write_results(args.out, rows, meta, len(runs))
    if rows:
        print("\n".join(summary_lines(rows)))
        print(f"wrote {args.out} and {args.out.with_suffix('.json')}")


if __name__ == "__main__":
    main()
