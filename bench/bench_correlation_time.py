"""Which correlation time of the GNSS-IMU error should the graph assume? (run on demand, not a test)

  .venv/bin/python bench/bench_correlation_time.py [--cases sparse_pine:profiler:1,dense_spruce:profiler:1,...]
                                                   [--taus 15,30,60,0] [--cache DIR]
                                                   [--out bench/results/correlation_time.md]

The graph models the GNSS-IMU error as a smooth Gauss–Markov process of correlation time
``graph.drift_time_s`` (0: the time estimated from the stems' pass pairs,
forestslam.backend.drift_time). The scenes' simulated errors have their own correlation times
(``gnss.correlation_s``: sparse_pine 30 s, dense_spruce 60 s, sloped_mixed 12 s). Per case (scene,
scanner, seed) this simulates the survey and runs the front-end once (cached in ``--cache``, keyed by
the scene's settings), then the back-end once per assumed τ, and measures the corrected trajectory
against the truth in the stand (samples whose true position lies in the plot):

- rmse_m: horizontal RMSE; offset_m: norm of its mean (the stand's common shift); rel_m: RMS about
  that mean; turn_deg: mean yaw error (the stand's common turn); yaw_rms_deg: RMS yaw error;
- shift_sigma_m / turn_sigma_deg: the posterior 1-σ the correction reports for them (larger axis);
- open_in_m / open_out_m: horizontal RMSE on open-sky samples (reported 1-σ <= 5 cm), input / output;
- tau_used_s, tau_estimated_s: the τ the graph used, and the one the pass pairs suggest.

It writes the Markdown table (the command at its top) and, per case, which assumed τ placed the stand
best (smallest offset).
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import pickle
import shlex
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from forestslam.backend.rounds import run_backend
from forestslam.config import Config, config_from_dict, config_to_dict
from forestslam.frontend.run import run_frontend
from forestslam.simulate import load_scene, save_survey, simulate_survey, with_scanner
from forestslam.validation import validate_inputs

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CASES = (
    "sparse_pine:profiler:1,sparse_pine:profiler:2,dense_spruce:profiler:1,dense_spruce:profiler:2,"
    "sloped_mixed:profiler:1,sloped_mixed:profiler:2"
)
COLUMNS = (
    "rmse_m",
    "offset_m",
    "rel_m",
    "turn_deg",
    "yaw_rms_deg",
    "shift_sigma_m",
    "turn_sigma_deg",
    "open_in_m",
    "open_out_m",
)


def front_end(scene_name: str, scanner: str, seed: int, cache: Path):
    """(survey, front-end result, checked trajectory) of one case, simulated and cached once."""
    scene = with_scanner(load_scene(scene_name), scanner)
    key = hashlib.sha1(repr(scene).encode()).hexdigest()[:10]
    path = cache / f"{scene_name}_{scanner}_{seed}_{key}.pkl"
    if not path.exists():
        survey = simulate_survey(scene, seed)
        with tempfile.TemporaryDirectory() as tmp:
            save_survey(tmp, survey)
            checked = validate_inputs(f"{tmp}/survey.laz", f"{tmp}/trajectory.csv", Config(), None)
            fe = run_frontend(f"{tmp}/survey.laz", Config(), trajectory=checked.trajectory)
        cache.mkdir(parents=True, exist_ok=True)
        path.write_bytes(pickle.dumps((survey, fe, checked.trajectory), protocol=5))
    return pickle.loads(path.read_bytes())


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(a**2)))


def measure(survey, fe, nav, be) -> dict:
    """The columns of one back-end run against the simulator's truth."""
    shift = fe.origin_m - survey.origin_m
    truth, plot, cor = survey.truth, survey.scene.plot, be.trajectory
    x, y = truth.xyz_m[:, 0], truth.xyz_m[:, 1]
    inside = (x >= 0) & (x <= plot.size_x_m) & (y >= 0) & (y <= plot.size_y_m)
    err_out = (cor.xyz_m - (truth.xyz_m - shift))[:, :2]
    err_in = (nav.xyz_m - (truth.xyz_m - shift))[:, :2]
    yaw = (cor.rpy_deg[:, 2] - truth.rpy_deg[:, 2] + 180.0) % 360.0 - 180.0
    open_sky = np.hypot(*nav.sigma_xyz_m[:, :2].T) / np.sqrt(2) <= 0.05
    offset = err_out[inside].mean(axis=0)
    placed = be.verdict.get("absolute_reference") or {}
    return dict(
        rmse_m=_rms(np.hypot(*err_out[inside].T)),
        offset_m=float(np.hypot(*offset)),
        rel_m=_rms(np.hypot(*(err_out[inside] - offset).T)),
        turn_deg=float(yaw[inside].mean()),
        yaw_rms_deg=_rms(yaw[inside]),
        shift_sigma_m=float(np.max(placed.get("stand_shift_sigma_m") or [np.nan])),
        turn_sigma_deg=float(placed.get("stand_turn_sigma_deg") or np.nan),
        open_in_m=_rms(np.hypot(*err_in[open_sky].T)),
        open_out_m=_rms(np.hypot(*err_out[open_sky].T)),
        tau_used_s=be.drift_time.seconds,
        tau_estimated_s=be.drift_time.estimated_s,
    )


def with_tau(tau_s: float) -> Config:
    d = config_to_dict(Config())
    d["graph"]["drift_time_s"] = tau_s
    return config_from_dict(d)


def write_table(out: Path, rows: list[dict], command: str) -> None:
    head = ["case", "true tau_s", "assumed", "tau_used_s", "tau_estimated_s", *COLUMNS]
    lines = [
        f"`{command}`",
        "",
        f"date: {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')}",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for r in rows:
        cells = [
            r["case"],
            f"{r['true_tau_s']:g}",
            r["assumed"],
            f"{r['tau_used_s']:.1f}",
            f"{r['tau_estimated_s']:.1f}",
        ]
        lines.append("| " + " | ".join(cells + [f"{r[c]:.4f}" for c in COLUMNS]) + " |")
    lines += ["", "Mean over the cases, per assumed correlation time:", ""]
    for assumed in dict.fromkeys(r["assumed"] for r in rows):
        mine = [r for r in rows if r["assumed"] == assumed]
        held = sum(r["offset_m"] <= 2 * np.sqrt(2) * r["shift_sigma_m"] for r in mine)
        turned = sum(abs(r["turn_deg"]) <= 2 * r["turn_sigma_deg"] for r in mine)
        means = ", ".join(
            f"{c} {np.mean([r[c] for r in mine]):.4f}" for c in ("rmse_m", "offset_m", "rel_m", "yaw_rms_deg")
        )
        lines.append(
            f"- {assumed}: {means}; offset within 2σ (√2 × the larger axis' 1-σ) in {held} of {len(mine)}, "
            f"turn within 2σ in {turned} of {len(mine)}"
        )
    lines += ["", "Best-placed stand (smallest offset_m) per case:", ""]
    for case in dict.fromkeys(r["case"] for r in rows):
        mine = [r for r in rows if r["case"] == case]
        best = min(mine, key=lambda r: r["offset_m"])
        lines.append(f"- {case}: assumed {best['assumed']} ({best['offset_m']:.4f} m)")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    out.with_suffix(".json").write_text(json.dumps({"command": command, "rows": rows}, indent=1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default=DEFAULT_CASES, help="comma-separated scene:scanner:seed")
    ap.add_argument("--taus", default="15,30,60,0", help="assumed correlation times (s); 0 = estimated")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "forestslam-bench-fe")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "correlation_time.md")
    ap.add_argument("--print-only", action="store_true", help="rewrite --out from the rows in its .json")
    args = ap.parse_args()
    if args.print_only:
        saved = json.loads(args.out.with_suffix(".json").read_text())
        write_table(args.out, saved["rows"], saved["command"])
        return
    command = shlex.join([".venv/bin/python", "bench/bench_correlation_time.py", *sys.argv[1:]])
    rows = []
    for case in args.cases.split(","):
        scene_name, scanner, seed = case.split(":")
        survey, fe, nav = front_end(scene_name, scanner, int(seed), args.cache)
        for tau in (float(t) for t in args.taus.split(",")):
            t0 = time.perf_counter()
            be = run_backend(fe.observations, nav, with_tau(tau))
            row = dict(
                case=case,
                true_tau_s=survey.scene.gnss.correlation_s,
                assumed="estimated" if tau == 0 else f"{tau:g} s",
                **measure(survey, fe, nav, be),
            )
            rows.append(row)
            print(
                case, row["assumed"], f"offset {row['offset_m']:.4f} m", f"{time.perf_counter() - t0:.0f} s", flush=True
            )
            write_table(args.out, rows, command)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
