"""Scale benchmark of issue 6: a long simulated survey corrected end to end, against the read+write floor.

Run on demand (not a test), from the repository root:

    .venv/bin/python bench/bench_scale.py                                  # 10-minute survey, sparse_pine
    .venv/bin/python bench/bench_scale.py --profile-rate-hz 125 --reuse    # denser scanner: 30.6 M points
    .venv/bin/python bench/bench_scale.py --hour --reuse                   # 720 000 poses, thinned cloud
    .venv/bin/python bench/bench_scale.py [--hour] --print-only            # the tables of the last run again

Steps, each printed as it ends (all files under --out, default bench/out/scale):

1. survey: ``simulate_survey`` + ``save_survey`` into OUT/survey, in a child process so its peak RSS is
   its own (reused with --reuse when OUT/survey/scene.json holds the same effective scene and seed);
2. floor: the survey LAZ read chunk by chunk with laspy and written back to a LAZ with laspy's chunked
   writer (same chunk size and lazrs backend as forestslam), in this run, then deleted;
3. correct: ``forestslam.correct(survey, trajectory, OUT/corrected)`` in a child process; its report
   gives per-stage wall time and the graph of every round; RSS is sampled every 0.1 s in the child
   (peak per stage) and ``ru_maxrss`` gives the true peak;
4. read back: OUT/corrected/corrected.laz against the input, chunk by chunk: point count, every raw
   field but X, Y, Z byte for byte, xyz finite and inside the header bounds (laspy issue 352);
   ``check_read_back`` is also what tests/test_readback.py runs on small corrected clouds (one of them
   written in many chunks), so the suite covers the check and this benchmark applies it to big outputs;
5. accuracy: horizontal trajectory RMSE where the true platform is inside the plot (stems in view) and
   mean stem-position error against reference_stems.csv (DBH >= 10 cm, one-to-one within 0.5 m), before
   and after; with --baseline S the same pipeline on an S-second survey of the same scene gives the
   short-scene accuracy to compare with ("same": RMSE after <= max(1.25 x short, short + 1 cm)); the
   "rigid-aligned" RMSE is the corrected trajectory's after the best 2D rotation + translation onto the
   truth, i.e. its internal error without a common shift or turn of the whole stand (which stems, seen
   only relative to each other, cannot observe). The same errors are also given by the time from the
   nearest open-sky fix (reported 1-sigma <= 5 cm): GNSS there is the survey's only absolute
   reference, so a long survey whose lanes stay under canopy for minutes is compared with the short
   one at the same distance from it.

Targets. 10-minute case: >= 20 M points, >= 120 000 poses, end-to-end <= 4 x floor, peak RSS <= 3 GB.
sparse_pine's own scanner (50 profiles/s x 0.5 deg) should give about 12 M points in 600 s (not run;
30.6 M at 125 profiles/s), too few: the run warns; use --profile-rate-hz 125. The simulator holds the
whole cloud and its copies in memory, about 440 bytes per point at peak (13.6 GB for 30.6 M points).
--hour: 3600 s (720 000 poses) with the scanner thinned to 1.0 deg between beams (half the points:
39.5 M for sparse_pine, 17.4 GB in the simulator); on a 150 s sparse_pine survey 1.0 deg keeps 20 of
36 landmarks, 1.5 deg 11 and 2.0 deg 5 (25 profiles/s at 0.5 deg, the same halving, 16), so coarser
thinning would test a graph with almost no stem factors. Target: the back-end (associate + build +
optimise, all rounds) <= 600 s and peak RSS <= 8 GB.

Timings are wall clock on a shared machine: the load average and each child's CPU time are printed so
contention shows (CPU/wall well below the cores used means the child waited for a core).

Results. The tables printed at the end are also written as Markdown to --results (default
bench/results/scale.md, scale_hour.md with --hour, scale_controlN.md / scale_hour_controlN.md with
--control N; --no-results: none), headed by the exact command, the date (UTC), the machine and the code
version; --print-only writes them again from the saved run, with that run's command, date and machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import importlib.util
import json
import math
import os
import platform
import resource
import shlex
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
GB = 1e9
MIN_POINTS_10MIN = 20_000_000
CHILD_STAGES = ("simulate", "correct")
HOUR_DURATION_S = 3600.0
HOUR_ANGULAR_STEP_DEG = 1.0
SAME_ACCURACY_FACTOR, SAME_ACCURACY_SLACK_M = 1.25, 0.01


@dataclasses.dataclass(frozen=True)
class Targets:
    min_points: int | None
    min_poses: int
    max_floor_ratio: float | None
    max_rss_gb: float
    max_backend_s: float | None


TARGETS_10MIN = Targets(MIN_POINTS_10MIN, 120_000, 4.0, 3.0, None)
TARGETS_HOUR = Targets(None, 720_000, None, 8.0, 600.0)


# --- scene and survey --------------------------------------------------------------------------------


def effective_scene(spec: dict):
    """The scene as simulated: shipped or TOML scene, scanner overrides, plot length for the duration."""
    from forestslam.simulate import load_scene, scene_for_duration

    scene = load_scene(spec["scene"])
    changes = {k: spec[k] for k in ("profile_rate_hz", "angular_step_deg") if spec.get(k) is not None}
    if changes:
        scene = dataclasses.replace(scene, scanner=dataclasses.replace(scene.scanner, **changes))
    return scene_for_duration(scene, spec["duration_s"])


def beams_per_s(scene) -> float:
    sc = scene.scanner
    return sc.profile_rate_hz * round(360.0 / sc.angular_step_deg) * (1.0 - sc.blind_sector_deg / 360.0)


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flatten(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def reuse_problem(survey_dir: Path, scene, seed: int) -> str | None:
    """Why the survey in ``survey_dir`` cannot be reused for ``scene`` and ``seed`` (None: it can)."""
    from forestslam.simulate import SURVEY_FILES

    missing = [f for f in SURVEY_FILES if not (survey_dir / f).exists()]
    if missing:
        return f"{survey_dir} lacks {', '.join(missing)}"
    saved = json.loads((survey_dir / "scene.json").read_text())
    want = json.loads(json.dumps(dataclasses.asdict(scene), default=list))
    if saved.get("seed") != seed:
        return f"{survey_dir}/scene.json has seed {saved.get('seed')}, not {seed}"
    flat_saved, flat_want = _flatten(saved.get("scene", {})), _flatten(want)
    diff = [
        f"{k}: {flat_saved.get(k)!r} there, {flat_want.get(k)!r} here"
        for k in sorted(set(flat_saved) | set(flat_want))
        if flat_saved.get(k) != flat_want.get(k)
    ]
    if diff:
        return f"{survey_dir}/scene.json describes another scene ({'; '.join(diff[:3])})"
    return None


# --- child processes: their own peak RSS -----------------------------------------------------------


class RssSampler:
    """Resident set size of this process every ``period_s`` (Linux /proc), as (seconds since start, bytes)."""

    def __init__(self, period_s: float = 0.1) -> None:
        self.period_s, self.samples = period_s, []
        self._stop = threading.Event()
        self._page = os.sysconf("SC_PAGE_SIZE")
        self.t0 = time.perf_counter()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                with open("/proc/self/statm") as f:
                    rss = int(f.read().split()[1]) * self._page
            except OSError:
                return
            self.samples.append((time.perf_counter() - self.t0, rss))
            self._stop.wait(self.period_s)

    def __enter__(self) -> "RssSampler":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def peaks(self, stages: list[tuple[str, float, float]]) -> dict[str, float]:
        """Largest sample in each (name, start_s, end_s) window, bytes (nan when none fell in it)."""
        t = np.array([s[0] for s in self.samples])
        rss = np.array([s[1] for s in self.samples], dtype=np.float64)
        out = {}
        for name, a, b in stages:
            sel = (t >= a) & (t <= b)
            out[name] = float(rss[sel].max()) if sel.any() else float("nan")
        return out


def _self_usage() -> dict:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return {"peak_rss_bytes": ru.ru_maxrss * 1024, "cpu_user_s": ru.ru_utime, "cpu_sys_s": ru.ru_stime}


def child_simulate(spec: dict, result_path: Path) -> None:
    from forestslam.simulate import save_survey, simulate_survey

    scene = effective_scene(spec)
    out = Path(spec["survey_dir"])
    out.mkdir(parents=True, exist_ok=True)
    with RssSampler() as sampler:
        survey = simulate_survey(scene, spec["seed"])
        t_sim = time.perf_counter() - sampler.t0
        save_survey(out, survey)
        t_end = time.perf_counter() - sampler.t0
    result = {
        "simulate_s": t_sim,
        "save_s": t_end - t_sim,
        "summary": survey.summary,
        "stage_peak_rss_bytes": sampler.peaks([("simulate", 0.0, t_sim), ("save", t_sim, t_end)]),
        **_self_usage(),
    }
    result_path.write_text(json.dumps(result, indent=1))
    (out / "simulate.json").write_text(json.dumps(result, indent=1))


def child_correct(spec: dict, result_path: Path) -> None:
    import logging

    from forestslam import correct, load_config

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s", stream=sys.stderr)
    cfg = load_config(spec.get("config"))
    last = [None]

    def progress(stage: str, done: float, total: float) -> None:
        if stage != last[0]:
            print(f"{time.strftime('%H:%M:%S')} stage {stage}", file=sys.stderr, flush=True)
            last[0] = stage

    with RssSampler() as sampler:
        res = correct(
            spec["survey"],
            spec["trajectory"],
            spec["out_dir"],
            cfg,
            progress=progress,
            control_path=spec.get("control"),
        )
    rep = res.report()
    tm = rep["timings_s"]
    # timings_s: validate, frontend and total run from the start; backend, stems_corrected, write are durations.
    edges = [("validate", 0.0, tm["validate"]), ("frontend", tm["validate"], tm["frontend"])]
    t = tm["frontend"]
    for name in ("backend", "stems_corrected", "write"):
        edges.append((name, t, t + tm.get(name, 0.0)))
        t += tm.get(name, 0.0)
    result = {"report": rep, "stage_peak_rss_bytes": sampler.peaks(edges), **_self_usage()}
    result_path.write_text(json.dumps(result, indent=1, default=str))


def run_child(stage: str, spec: dict, work_dir: Path) -> dict:
    """Run one stage in a fresh interpreter; its stderr goes to WORK/STAGE.log. Returns its result + wall s."""
    work_dir.mkdir(parents=True, exist_ok=True)
    spec_path, result_path, log_path = (work_dir / f"{stage}.{s}" for s in ("spec.json", "result.json", "log"))
    spec_path.write_text(json.dumps(spec, indent=1))
    result_path.unlink(missing_ok=True)
    print(f"  {stage}: running in a child process (log: {log_path})", flush=True)
    t0 = time.perf_counter()
    with open(log_path, "w") as log:
        proc = subprocess.run(
            [sys.executable, __file__, "--child", stage, str(spec_path), str(result_path)],
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    wall = time.perf_counter() - t0
    if proc.returncode != 0 or not result_path.exists():
        tail = log_path.read_text().strip().splitlines()[-15:]
        raise SystemExit(
            f"{stage} failed (exit {proc.returncode}) after {wall:.0f} s; last lines of {log_path}:\n" + "\n".join(tail)
        )
    result = json.loads(result_path.read_text())
    result["wall_s"] = wall
    return result


# --- floor, read-back, accuracy ----------------------------------------------------------------------


def _laz_backend():
    import laspy

    return tuple(b for b in (laspy.LazBackend.LazrsParallel, laspy.LazBackend.Lazrs) if b.is_available())


def measure_floor(src: Path, dst: Path, chunk_points: int) -> dict:
    """Seconds to read ``src`` whole, chunk by chunk, and to write the chunks to the LAZ ``dst`` with laspy."""
    import laspy

    t_read = t_write = 0.0
    n = 0
    t_open = time.perf_counter()
    with laspy.open(src, laz_backend=_laz_backend()) as reader:
        with laspy.open(dst, mode="w", header=reader.header, do_compress=True, laz_backend=_laz_backend()) as writer:
            t_read += time.perf_counter() - t_open
            while True:
                t0 = time.perf_counter()
                points = reader.read_points(chunk_points)
                t1 = time.perf_counter()
                t_read += t1 - t0
                if len(points) == 0:
                    break
                writer.write_points(points)
                t_write += time.perf_counter() - t1
                n += len(points)
            t0 = time.perf_counter()
        t_write += time.perf_counter() - t0  # the last chunk, chunk table and header are written on close
    return {
        "points": n,
        "read_s": t_read,
        "write_s": t_write,
        "total_s": t_read + t_write,
        "bytes_in": src.stat().st_size,
        "bytes_out": dst.stat().st_size,
    }


def check_read_back(src: Path, out: Path, chunk_points: int) -> dict:
    """Compare ``out`` with ``src`` chunk by chunk: what differed (empty list: ok) and how far xyz moved."""
    import laspy

    problems: list[str] = []
    moved_max = 0.0
    moved_sum = 0.0
    n = 0
    t0 = time.perf_counter()
    with laspy.open(src, laz_backend=_laz_backend()) as a, laspy.open(out, laz_backend=_laz_backend()) as b:
        ha, hb = a.header, b.header
        if hb.point_count != ha.point_count:
            problems.append(f"header point count {hb.point_count:,} != input {ha.point_count:,}")
        names_a, names_b = list(ha.point_format.dimension_names), list(hb.point_format.dimension_names)
        if names_a != names_b:
            problems.append(f"dimensions differ: {sorted(set(names_a) ^ set(names_b))}")
        lo = np.asarray(hb.mins) - np.asarray(hb.scales) / 2
        hi = np.asarray(hb.maxs) + np.asarray(hb.scales) / 2
        seen_lo, seen_hi = np.full(3, np.inf), np.full(3, -np.inf)
        differing: dict[str, int] = {}
        while True:
            pa, pb = a.read_points(chunk_points), b.read_points(chunk_points)
            if len(pa) != len(pb):
                problems.append(f"chunk at point {n:,}: {len(pb):,} points read back, {len(pa):,} in the input")
                break
            if len(pa) == 0:
                break
            raw = [f for f in pa.array.dtype.names if f not in ("X", "Y", "Z")]
            for f in raw:
                if f not in pb.array.dtype.names:
                    differing[f] = differing.get(f, 0) + len(pa)
                    continue
                bad = int(np.count_nonzero(pa.array[f] != pb.array[f]))
                if bad:
                    differing[f] = differing.get(f, 0) + bad
            xyz_b = np.column_stack([np.asarray(pb.x), np.asarray(pb.y), np.asarray(pb.z)])
            xyz_a = np.column_stack([np.asarray(pa.x), np.asarray(pa.y), np.asarray(pa.z)])
            if not np.isfinite(xyz_b).all():
                problems.append(
                    f"chunk at point {n:,}: {int((~np.isfinite(xyz_b)).any(axis=1).sum()):,} non-finite coordinates"
                )
            outside = ((xyz_b < lo) | (xyz_b > hi)).any(axis=1)
            if outside.any():
                problems.append(f"chunk at point {n:,}: {int(outside.sum()):,} points outside the header bounds")
            seen_lo, seen_hi = np.minimum(seen_lo, xyz_b.min(axis=0)), np.maximum(seen_hi, xyz_b.max(axis=0))
            dh = np.hypot(xyz_b[:, 0] - xyz_a[:, 0], xyz_b[:, 1] - xyz_a[:, 1])
            moved_max, moved_sum = max(moved_max, float(dh.max())), moved_sum + float(dh.sum())
            n += len(pa)
        problems += [f"field {f} differs at {k:,} points" for f, k in differing.items()]
        if n != ha.point_count:
            problems.append(f"{n:,} points read back, input header counts {ha.point_count:,}")
        stale = np.maximum(np.abs(seen_lo - np.asarray(hb.mins)), np.abs(seen_hi - np.asarray(hb.maxs)))
        if n and (stale > np.asarray(hb.scales)).any():
            problems.append(f"header bounds are not the points' bounds (off by up to {stale.max():.3f} m)")
    return {
        "points": n,
        "problems": problems,
        "moved_mean_m": moved_sum / max(n, 1),
        "moved_max_m": moved_max,
        "seconds": time.perf_counter() - t0,
    }


def rigid_aligned_rmse_m(xy_m, truth_xy_m) -> float:
    """Horizontal RMSE after the best 2D rotation + translation onto the truth (Kabsch): the internal error."""
    a, b = xy_m - xy_m.mean(axis=0), truth_xy_m - truth_xy_m.mean(axis=0)
    u, _, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(u @ vt))
    rot = u @ np.diag([1.0, d]) @ vt
    return float(np.sqrt(np.mean(np.sum((a @ rot - b) ** 2, axis=1))))


OPEN_SKY_SIGMA_M = 0.05  # a reported horizontal 1-sigma this small: the GNSS has open sky
FROM_OPEN_SKY_BANDS_S = (0, 20, 40, 60, 90, 120, 240, math.inf)


def seconds_from_open_sky(nav) -> np.ndarray:
    """(n,) time from each pose to the nearest pose whose reported horizontal 1-sigma is open-sky; inf if none."""
    if nav.sigma_xyz_m is None:
        return np.full(len(nav), np.inf)
    t = nav.time_s
    t_open = t[np.hypot(*nav.sigma_xyz_m[:, :2].T) / np.sqrt(2) <= OPEN_SKY_SIGMA_M]
    if len(t_open) == 0:
        return np.full(len(t), np.inf)
    k = np.searchsorted(t_open, t)
    return np.minimum(
        np.abs(t - t_open[np.clip(k - 1, 0, len(t_open) - 1)]), np.abs(t_open[np.clip(k, 0, len(t_open) - 1)] - t)
    )


STEM_MIN_DBH_M, STEM_GATE_M = 0.10, 0.5


def stem_error(stems_xy: np.ndarray, ref_xy: np.ndarray, ref_dbh: np.ndarray) -> tuple[float, int, int]:
    """Mean position error of the stems matched one-to-one within 0.5 m to the reference stems of DBH >= 10 cm,
    and the (matched, eligible) counts: bench_correct's ``stem_error`` without its relative and rigid variants."""
    from forestslam.report.metrics import match_stems

    big = ref_dbh >= STEM_MIN_DBH_M
    m = match_stems(stems_xy, ref_xy[big], gate_m=STEM_GATE_M)
    mean = float(m.distance_m.mean()) if len(m.distance_m) else float("nan")
    return mean, len(m.detected), int(big.sum())


def pick_control(xy: np.ndarray, dbh: np.ndarray, n: int) -> np.ndarray:
    """Rows of n reference stems (DBH >= 15 cm) spread over the plot: farthest-point order from the stem nearest
    the plot's south-west corner, as a surveyor would spread control trees (bench_correct picks them so too)."""
    from scipy.spatial.distance import cdist

    big = np.flatnonzero(dbh >= 0.15)
    chosen = [int(big[np.argmin(np.hypot(*(xy[big] - xy[big].min(axis=0)).T))])]
    while len(chosen) < min(n, len(big)):
        chosen.append(int(big[np.argmax(cdist(xy[big], xy[chosen]).min(axis=1))]))
    return np.array(chosen, int)


def write_control(path: Path, ref, rows: np.ndarray, noise_m: float, seed: int) -> Path:
    """The control table of reference stems ``rows`` (world metres), positions disturbed by ``noise_m`` per axis."""
    from forestslam.io.stems_table import write_stem_table

    xy = ref.xy_m[rows] + np.random.default_rng(10_000 + seed).normal(0, noise_m, (len(rows), 2))
    columns = {"id": ref.id[rows], "x": xy[:, 0], "y": xy[:, 1], "dbh": ref.dbh_m[rows]}
    return write_stem_table(path, columns, origin_m=np.zeros(3))


def accuracy(survey_dir: Path, corrected_dir: Path) -> dict:
    """Trajectory RMSE inside the plot and stem error, before and after, against the simulator's truth."""
    from forestslam.io.stems_table import read_reference_stems
    from forestslam.io.trajectory import read_trajectory

    meta = json.loads((survey_dir / "scene.json").read_text())
    origin = np.asarray(meta["origin_m"], dtype=np.float64)  # the plot's south-west corner
    plot = meta["scene"]["plot"]
    truth = read_trajectory(survey_dir / "truth_trajectory.csv", origin_m=origin)
    nav = read_trajectory(survey_dir / "trajectory.csv", origin_m=origin)
    cor = read_trajectory(corrected_dir / "trajectory_corrected.csv", origin_m=origin)
    truth_xyz, _ = truth.interpolate(nav.time_s)
    inside = (
        (truth_xyz[:, 0] >= 0)
        & (truth_xyz[:, 0] <= plot["size_x_m"])
        & (truth_xyz[:, 1] >= 0)
        & (truth_xyz[:, 1] <= plot["size_y_m"])
    )
    if not np.array_equal(cor.time_s, nav.time_s):
        raise SystemExit(f"{corrected_dir}/trajectory_corrected.csv has other times than the input trajectory")
    err = {k: np.hypot(*(t.xyz_m - truth_xyz)[inside, :2].T) for k, t in (("before", nav), ("after", cor))}
    rmse = {k: float(np.sqrt(np.mean(e**2))) for k, e in err.items()}
    from_sky = seconds_from_open_sky(nav)[inside]
    bands = []
    for lo, hi in zip(FROM_OPEN_SKY_BANDS_S[:-1], FROM_OPEN_SKY_BANDS_S[1:]):
        m = (from_sky >= lo) & (from_sky < hi)
        if m.any():
            bands.append(
                {
                    "from_s": lo,
                    "to_s": hi,
                    "poses": int(m.sum()),
                    "rmse_before_m": float(np.sqrt(np.mean(err["before"][m] ** 2))),
                    "rmse_after_m": float(np.sqrt(np.mean(err["after"][m] ** 2))),
                }
            )
    ref = read_reference_stems(survey_dir / "reference_stems.csv", origin_m=origin)
    stems = {}
    for k, name in (("before", "stems_input.csv"), ("after", "stems.csv")):
        det = read_reference_stems(corrected_dir / name, origin_m=origin, allow_empty=True)
        stems[k] = stem_error(det.xy_m, ref.xy_m, ref.dbh_m)
    return {
        "inside_fraction": float(inside.mean()),
        "traj_rmse_before_m": rmse["before"],
        "traj_rmse_after_m": rmse["after"],
        "traj_p95_after_m": float(np.percentile(err["after"], 95)),
        "traj_max_after_m": float(err["after"].max()),
        "traj_rigid_after_m": rigid_aligned_rmse_m(cor.xyz_m[inside, :2], truth_xyz[inside, :2]),
        "reduction_pct": 100 * (1 - rmse["after"] / rmse["before"]),
        "stem_err_before_m": stems["before"][0],
        "stem_err_after_m": stems["after"][0],
        "matched_after": f"{stems['after'][1]}/{stems['after'][2]}",
        "by_time_from_open_sky": bands,
    }


# --- one survey: simulate (or reuse), floor, correct, check ---------------------------------------


def survey_spec(args, duration_s: float, angular_step_deg: float | None) -> dict:
    return {
        "scene": args.scene,
        "seed": args.seed,
        "duration_s": duration_s,
        "profile_rate_hz": args.profile_rate_hz,
        "angular_step_deg": angular_step_deg,
    }


def prepare_survey(spec: dict, survey_dir: Path, reuse: bool) -> dict:
    """Simulate into ``survey_dir`` unless --reuse finds the same survey there; the simulator's numbers."""
    scene = effective_scene(spec)
    print(
        f"scene {scene.name}: plot {scene.plot.size_x_m:.0f} x {scene.plot.size_y_m:.0f} m, "
        f"{scene.platform.lane_count} lanes, scanner {scene.scanner.profile_rate_hz:g} profiles/s x "
        f"{scene.scanner.angular_step_deg:g} deg = {beams_per_s(scene):,.0f} beams/s",
        flush=True,
    )
    problem = reuse_problem(survey_dir, scene, spec["seed"]) if reuse else "no --reuse"
    if problem is None:
        print(f"  survey: reusing {survey_dir}", flush=True)
        stats_path = survey_dir / "simulate.json"
        sim = json.loads(stats_path.read_text()) if stats_path.exists() else {}
        sim["reused"] = True
        sim.setdefault("summary", json.loads((survey_dir / "scene.json").read_text())["summary"])
        return sim
    if reuse:
        print(f"  survey: not reusable ({problem}); simulating", flush=True)
    if survey_dir.exists():
        shutil.rmtree(survey_dir)
    sim = run_child("simulate", {**spec, "survey_dir": str(survey_dir)}, survey_dir.parent / "logs")
    sim["reused"] = False
    return sim


def _control_suffix(args) -> str:
    """Runs with control stems keep their own outputs beside the plain run's (same survey)."""
    return f"_control{args.control}" if getattr(args, "control", 0) else ""


def run_case(args, spec: dict, out: Path, *, floor: bool) -> dict:
    """Survey, floor, correction, read-back and accuracy of one survey under ``out``."""
    from forestslam import load_config
    from forestslam.io.las_header import read_las_info
    from forestslam.io.trajectory import read_trajectory

    survey_dir, corrected_dir = out / "survey", out / ("corrected" + _control_suffix(args))
    sim = prepare_survey(spec, survey_dir, args.reuse)
    survey, trajectory = survey_dir / "survey.laz", survey_dir / "trajectory.csv"
    n_points = read_las_info(survey).point_count
    n_poses = len(read_trajectory(trajectory))
    print(
        f"  survey: {n_points:,} points, {n_poses:,} trajectory rows, {survey.stat().st_size / 1e6:,.0f} MB LAZ",
        flush=True,
    )
    chunk_points = load_config(args.config).io.chunk_points
    fl = None
    if floor:
        print("  floor: reading and writing the LAZ with laspy", flush=True)
        copy_path = out / "floor_copy.laz"
        fl = measure_floor(survey, copy_path, chunk_points)
        copy_path.unlink()
        print(f"  floor: read {fl['read_s']:.1f} s + write {fl['write_s']:.1f} s = {fl['total_s']:.1f} s", flush=True)
    if corrected_dir.exists():
        shutil.rmtree(corrected_dir)
    corrected_dir.mkdir(parents=True)
    control = None
    if args.control:
        from forestslam.io.stems_table import read_reference_stems

        ref = read_reference_stems(survey_dir / "reference_stems.csv", origin_m=np.zeros(3))
        rows = pick_control(ref.xy_m, ref.dbh_m, args.control)
        control = write_control(out / f"control{args.control}.csv", ref, rows, args.control_noise, spec["seed"])
        print(f"  control: {len(rows)} reference stems as control stems ({control}; they count in the stem error too)")
    cor = run_child(
        "correct",
        {
            "survey": str(survey),
            "trajectory": str(trajectory),
            "out_dir": str(corrected_dir),
            "config": args.config,
            "control": str(control) if control else None,
        },
        out / "logs",
    )
    print(f"  correct: {cor['wall_s']:.0f} s wall, peak RSS {cor['peak_rss_bytes'] / GB:.2f} GB", flush=True)
    back = check_read_back(survey, corrected_dir / "corrected.laz", chunk_points) if floor else None
    acc = accuracy(survey_dir, corrected_dir)
    return {
        "spec": spec,
        "points": n_points,
        "poses": n_poses,
        "simulate": sim,
        "floor": fl,
        "correct": cor,
        "read_back": back,
        "accuracy": acc,
    }


# --- printing -------------------------------------------------------------------------------------


def _rate(points: int, seconds: float | None) -> str:
    return f"{points / seconds / 1e6:.2f} M/s" if seconds else "-"


def _gb(b) -> str:
    return "-" if b is None or (isinstance(b, float) and math.isnan(b)) else f"{b / GB:.2f}"


def print_table(head: tuple, rows: list[tuple]) -> None:
    cells = [[str(c) for c in r] for r in [head, *rows]]
    widths = [max(len(r[i]) for r in cells) for i in range(len(head))]
    for j, r in enumerate(cells):
        print(
            "  "
            + " | ".join(
                c.ljust(w) if i in (0, len(r) - 1) else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))
            ).rstrip()
        )
        if j == 0:
            print("  " + "-+-".join("-" * w for w in widths))


class Tables:
    """The run's titles, tables and lines: printed as they come and kept, so that the results Markdown holds
    the same numbers as the console."""

    def __init__(self) -> None:
        self.blocks: list[tuple] = []

    def title(self, text: str) -> None:
        print(f"\n{text}")
        self.blocks.append(("title", text))

    def table(self, head: tuple, rows: list[tuple]) -> None:
        print_table(head, rows)
        self.blocks.append(("table", head, rows))

    def note(self, text: str) -> None:
        """A line under the table before it."""
        print(f"  {text}")
        self.blocks.append(("line", text))

    def paragraph(self, text: str) -> None:
        print(f"\n{text}")
        self.blocks.append(("line", text))

    def markdown(self) -> list[str]:
        lines: list[str] = []
        for kind, *body in self.blocks:
            if kind == "title":
                lines += ["", f"## {body[0]}", ""]
            elif kind == "table":
                head, rows = body
                # Aligned as on the console: names and notes left, numbers right.
                align = [":---" if i in (0, len(head) - 1) else "---:" for i in range(len(head))]
                lines += [_md_row(head), _md_row(align)] + [_md_row(r) for r in rows]
            else:
                lines += ["", body[0]]
        return lines


def _md_row(cells) -> str:
    return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"


def print_case(
    out: Tables, case: dict, targets: Targets, baseline: dict | None
) -> list[tuple[str, bool | str | None, str]]:
    """Print the tables of one case; return the checks against the targets (name, passed, detail)."""
    n, sim, fl, cor = case["points"], case["simulate"], case["floor"], case["correct"]
    rep = cor["report"]
    tm = rep["timings_s"]
    peaks = cor["stage_peak_rss_bytes"]
    cpu = cor["cpu_user_s"] + cor["cpu_sys_s"]
    out.title(f"stages ({n:,} points, {case['poses']:,} poses)")
    rows = []
    if not sim.get("reused") or "simulate_s" in sim:
        sp = sim.get("stage_peak_rss_bytes", {})
        rows.append(
            (
                "simulate" + (" (earlier run)" if sim.get("reused") else ""),
                f"{sim['simulate_s']:.1f}",
                _rate(n, sim["simulate_s"]),
                _gb(sp.get("simulate")),
                "",
            )
        )
        rows.append(("save_survey", f"{sim['save_s']:.1f}", _rate(n, sim["save_s"]), _gb(sp.get("save")), ""))
    if fl:
        rows += [
            ("floor: laspy read", f"{fl['read_s']:.1f}", _rate(n, fl["read_s"]), "-", ""),
            ("floor: laspy write", f"{fl['write_s']:.1f}", _rate(n, fl["write_s"]), "-", ""),
            ("floor: read + write", f"{fl['total_s']:.1f}", _rate(n, fl["total_s"]), "-", "1.00 x floor"),
        ]
    durations = {
        "validate": tm["validate"],
        "frontend": tm["frontend"] - tm["validate"],
        "backend": tm["backend"],
        "stems_corrected": tm["stems_corrected"],
        "write": tm.get("write", 0.0),
    }
    per_points = {"frontend", "write"}
    for name, s in durations.items():
        share = f"{100 * s / tm['total']:.0f} % of total"
        rows.append(
            (f"correct: {name}", f"{s:.1f}", _rate(n, s) if name in per_points else "-", _gb(peaks.get(name)), share)
        )
    ratio = tm["total"] / fl["total_s"] if fl else None
    rows.append(
        (
            "correct: end to end",
            f"{tm['total']:.1f}",
            _rate(n, tm["total"]),
            _gb(cor["peak_rss_bytes"]),
            f"{ratio:.2f} x floor" if ratio else "",
        )
    )
    rows.append(
        (
            "correct: child process",
            f"{cor['wall_s']:.1f}",
            "-",
            _gb(cor["peak_rss_bytes"]),
            f"CPU {cpu:.0f} s = {cpu / cor['wall_s']:.2f} cores (imports included)",
        )
    )
    out.table(("stage", "wall s", "points/s", "peak RSS GB", "note"), rows)

    out.title("graph rounds")
    g_rows = []
    for i, r in enumerate(rep["rounds"], 1):
        g, a = r["graph"], r["association"]
        g_rows.append(
            (
                i,
                f"{r['gate_m']:.2f}",
                "centres" if r["coarse"] else "circles",
                f"{g['poses']:,}",
                f"{g['landmarks']:,}",
                f"{a.get('used', 0):,} / {a.get('unmatched', 0):,}",
                f"{g['factors']:,}",
                g["relinearisations"],
                g["iterations"],
                f"{g['build_s']:.1f}",
                f"{g['solve_s']:.1f}",
                f"{g['initial_error']:.4g} -> {g['final_error']:.4g}",
            )
        )
    out.table(
        (
            "round",
            "gate m",
            "terms",
            "poses",
            "landmarks",
            "obs used / unmatched",
            "factors",
            "relin",
            "LM iter",
            "build s",
            "solve s",
            "error",
        ),
        g_rows,
    )
    out.note(
        f"observations {rep['observations']['total']:,}, stems detected {rep['stems_detected']:,}, "
        f"constrained fraction {rep['constrained_fraction']:.3f}"
    )

    acc = case["accuracy"]
    out.title(f"accuracy (truth platform inside the plot: {100 * acc['inside_fraction']:.0f} % of poses)")
    a_rows = [
        (
            "this survey",
            f"{acc['traj_rmse_before_m']:.4f}",
            f"{acc['traj_rmse_after_m']:.4f}",
            f"{acc['traj_p95_after_m']:.4f}",
            f"{acc['traj_max_after_m']:.4f}",
            f"{acc['traj_rigid_after_m']:.4f}",
            f"{acc['reduction_pct']:.1f}",
            f"{acc['stem_err_before_m']:.4f}",
            f"{acc['stem_err_after_m']:.4f}",
            acc["matched_after"],
        )
    ]
    if baseline:
        b = baseline["accuracy"]
        a_rows.append(
            (
                f"short survey ({baseline['spec']['duration_s']:.0f} s)",
                f"{b['traj_rmse_before_m']:.4f}",
                f"{b['traj_rmse_after_m']:.4f}",
                f"{b['traj_p95_after_m']:.4f}",
                f"{b['traj_max_after_m']:.4f}",
                f"{b['traj_rigid_after_m']:.4f}",
                f"{b['reduction_pct']:.1f}",
                f"{b['stem_err_before_m']:.4f}",
                f"{b['stem_err_after_m']:.4f}",
                b["matched_after"],
            )
        )
    out.table(
        (
            "survey",
            "traj RMSE before m",
            "after m",
            "after p95 m",
            "after max m",
            "after, rigid-aligned m",
            "reduction %",
            "stem err before m",
            "after m",
            "matched (DBH>=10cm)",
        ),
        a_rows,
    )
    print_from_open_sky(
        out,
        acc,
        baseline["accuracy"] if baseline else None,
        f"short survey ({baseline['spec']['duration_s']:.0f} s)" if baseline else "",
    )

    checks: list[tuple[str, bool | str | None, str]] = []
    if targets.min_points is not None:
        checks.append(("points", n >= targets.min_points, f"{n:,} >= {targets.min_points:,}"))
    checks.append(("poses", case["poses"] >= targets.min_poses, f"{case['poses']:,} >= {targets.min_poses:,}"))
    if targets.max_floor_ratio is not None and ratio is not None:
        checks.append(
            (
                "end to end / floor",
                ratio <= targets.max_floor_ratio,
                f"{tm['total']:.0f} s / {fl['total_s']:.0f} s = {ratio:.2f} <= {targets.max_floor_ratio:g}",
            )
        )
    if targets.max_backend_s is not None:
        checks.append(
            (
                "back-end (build + optimise)",
                tm["backend"] <= targets.max_backend_s,
                f"{tm['backend']:.0f} s <= {targets.max_backend_s:.0f} s",
            )
        )
    checks.append(
        (
            "peak RSS of correct",
            cor["peak_rss_bytes"] <= targets.max_rss_gb * GB,
            f"{cor['peak_rss_bytes'] / GB:.2f} GB <= {targets.max_rss_gb:g} GB",
        )
    )
    if case["read_back"] is not None:
        rb = case["read_back"]
        checks.append(
            (
                "read back corrected.laz",
                not rb["problems"],
                "ok" if not rb["problems"] else "; ".join(rb["problems"][:5]),
            )
        )
    if baseline:
        short = baseline["accuracy"]["traj_rmse_after_m"]
        bound = max(SAME_ACCURACY_FACTOR * short, short + SAME_ACCURACY_SLACK_M)
        checks.append(
            (
                "accuracy as on the short survey",
                acc["traj_rmse_after_m"] <= bound,
                f"RMSE after {acc['traj_rmse_after_m']:.4f} m <= {bound:.4f} m",
            )
        )
    sim_peak = sim.get("peak_rss_bytes")
    if sim_peak is not None:
        checks.append(
            (
                "simulator peak RSS (information)",
                None if sim_peak <= 8 * GB else "WARN",
                f"{sim_peak / GB:.2f} GB"
                + (
                    ""
                    if sim_peak <= 8 * GB
                    else " > 8 GB: simulate_survey holds the whole cloud and its copies in memory"
                ),
            )
        )
    return checks


def print_from_open_sky(out: Tables, acc: dict, short: dict | None, short_name: str) -> None:
    """Trajectory RMSE inside the plot by time from the nearest open-sky fix, this survey beside the short one."""

    def key(b):
        return (b["from_s"], b["to_s"])

    mine = {key(b): b for b in acc.get("by_time_from_open_sky", [])}
    other = {key(b): b for b in (short or {}).get("by_time_from_open_sky", [])}
    if not mine:
        return
    rows = []
    for k in sorted(set(mine) | set(other)):
        label = f"{k[0]:.0f}-{k[1]:.0f} s" if math.isfinite(k[1]) else f">= {k[0]:.0f} s"
        row = [label]
        for d in (mine, other) if short else (mine,):
            b = d.get(k)
            row += (
                [f"{b['poses']:,}", f"{b['rmse_before_m']:.3f}", f"{b['rmse_after_m']:.3f}"] if b else ["-", "-", "-"]
            )
        rows.append(tuple(row))
    head = ["from open sky", "poses", "RMSE before m", "after m"]
    if short:
        head += [f"{short_name}: poses", "before m", "after m"]
    out.title(
        "accuracy by time from the nearest open-sky fix (reported 1-sigma <= "
        f"{100 * OPEN_SKY_SIGMA_M:.0f} cm), inside the plot"
    )
    out.table(tuple(head), rows)


def print_checks(out: Tables, checks) -> None:
    out.title("targets")
    out.table(
        ("check", "result", "detail"),
        [
            (name, "info" if ok is None else ok if isinstance(ok, str) else "PASS" if ok else "FAIL", detail)
            for name, ok, detail in checks
        ],
    )


# --- results Markdown -------------------------------------------------------------------------------


def command_line() -> str:
    """The command as typed from the repository root (the interpreter relative to it), with PYTHONPATH when set:
    it decides which forestslam the children import."""
    exe = os.path.relpath(sys.executable, REPO) if sys.executable.startswith(str(REPO)) else sys.executable
    script = os.path.relpath(Path(sys.argv[0]).resolve(), REPO)
    env = [f"PYTHONPATH={os.environ['PYTHONPATH']}"] if os.environ.get("PYTHONPATH") else []
    return shlex.join([*env, exe, script, *sys.argv[1:]])


def machine() -> str:
    """Platform, CPU count and model, total memory (Linux /proc) and Python version."""
    model = memory = None
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), None)
        with open("/proc/meminfo") as f:
            kib = next((int(line.split()[1]) for line in f if line.startswith("MemTotal:")), None)
        memory = f"{kib * 1024 / GB:.1f} GB memory" if kib else None
    except OSError:
        pass
    cpus = f"{os.cpu_count()} CPUs" + (f" ({model})" if model else "")
    return "; ".join(
        [platform.platform(), cpus, memory or "total memory unknown", f"Python {platform.python_version()}"]
    )


def code_version() -> str:
    """The commit of the forestslam the children import, and whether its forestslam/ or configs/ had uncommitted
    changes; where it is imported from when that is not this checkout."""
    found = importlib.util.find_spec("forestslam")
    package = Path(found.origin).resolve().parent if found and found.origin else REPO / "forestslam"
    tree = package.parent
    where = "" if tree == REPO else f" (forestslam imported from {package})"
    try:
        head = subprocess.run(
            ["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(tree), "status", "--porcelain", "--", "forestslam", "configs"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown (no git)" + where
    return head + (" with uncommitted changes in forestslam/ or configs/" if dirty else "") + where


def run_facts() -> dict:
    """What the results Markdown says made the numbers."""
    return {
        "command": command_line(),
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC"),
        "machine": machine(),
        "code": code_version(),
    }


def default_results(hour: bool, suffix: str) -> Path:
    return REPO / "bench" / "results" / f"scale{'_hour' if hour else ''}{suffix}.md"


def write_results(path: Path, saved: dict, tables: Tables, rewritten: dict | None = None) -> None:
    """The run's tables as Markdown under the command, date, machine and code that made them (``rewritten``: the
    facts of the --print-only run writing them again from the saved JSON)."""
    case = saved["case"]
    spec = case["spec"]
    scanner = [f"{k} {spec[k]:g}" for k in ("profile_rate_hz", "angular_step_deg") if spec.get(k) is not None]
    facts = saved.get("run") or dict.fromkeys(("command", "date", "machine", "code"), "not recorded")
    lines = [
        f"# bench_scale: {'hour' if saved['hour'] else '10-minute'} case",
        "",
        f"`{facts['command']}`",
        "",
        f"- survey: {spec['scene']}, seed {spec['seed']}, {spec['duration_s']:.0f} s"
        + (f", scanner {', '.join(scanner)}" if scanner else ""),
        f"- date: {facts['date']}",
        f"- machine: {facts['machine']}",
        f"- code: {facts['code']}",
    ]
    load = saved.get("load_average")
    if load:
        wall = saved.get("bench_wall_s")
        lines.append(
            f"- load average (1 min) at start {load[0][0]:.2f}, at end {load[1][0]:.2f}"
            + (f"; bench wall {wall:.0f} s" if wall is not None else "")
            + ": timings are contended when the load exceeds what this bench uses"
        )
    if rewritten:
        lines.append(
            f"- written again from the saved run (accuracy recomputed) by `{rewritten['command']}` on "
            f"{rewritten['date']}, code {rewritten['code']}"
        )
    lines += tables.markdown()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    print(f"results: {path}")


# --- main -----------------------------------------------------------------------------------------


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output folder (default bench/out/scale, bench/out/scale_hour with --hour)",
    )
    ap.add_argument("--scene", default="sparse_pine", help="shipped scene name or scene TOML path")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=None, help="survey length, s (default 600, 3600 with --hour)")
    ap.add_argument("--profile-rate-hz", type=float, default=None, help="override the scene's scanner profile rate")
    ap.add_argument(
        "--angular-step-deg",
        type=float,
        default=None,
        help=f"override the scene's angle between beams (default with --hour: {HOUR_ANGULAR_STEP_DEG})",
    )
    ap.add_argument("--reuse", action="store_true", help="reuse OUT/survey when it holds the same scene and seed")
    ap.add_argument("--hour", action="store_true", help="the hour-long trajectory (720 000 poses, thinned cloud)")
    ap.add_argument(
        "--baseline",
        type=float,
        default=180.0,
        help="also correct a survey this long (s) of the same scene for the short-scene accuracy; 0: skip",
    )
    ap.add_argument("--config", default=None, help="forestslam config TOML (default: the defaults)")
    ap.add_argument(
        "--print-only",
        action="store_true",
        help="print the tables of the run saved in OUT again (accuracy recomputed), run nothing",
    )
    ap.add_argument(
        "--control",
        type=int,
        default=0,
        metavar="N",
        help="give N reference stems spread over the plot to correct as control stems (outputs in "
        "OUT/corrected_controlN, numbers in OUT/bench_scale_controlN.json)",
    )
    ap.add_argument(
        "--control-noise",
        type=float,
        default=0.01,
        metavar="M",
        help="1-sigma per axis of the control stems' surveyed positions (m)",
    )
    ap.add_argument(
        "--results",
        type=Path,
        default=None,
        metavar="PATH",
        help="the results Markdown (default bench/results/scale.md, scale_hour.md with --hour; _controlN before "
        ".md with --control N)",
    )
    ap.add_argument("--no-results", action="store_true", help="write no results Markdown")
    ap.add_argument("--child", nargs=3, metavar=("STAGE", "SPEC", "RESULT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        stage, spec, result = args.child
        if stage not in CHILD_STAGES:
            raise SystemExit(f"unknown child stage {stage!r}")
        {"simulate": child_simulate, "correct": child_correct}[stage](json.loads(Path(spec).read_text()), Path(result))
        return

    duration = args.duration or (HOUR_DURATION_S if args.hour else 600.0)
    step = args.angular_step_deg
    if step is None and args.hour:
        step = HOUR_ANGULAR_STEP_DEG
    out = args.out or Path("bench/out/scale_hour" if args.hour else "bench/out/scale")
    targets = TARGETS_HOUR if args.hour else TARGETS_10MIN
    results = None if args.no_results else args.results or default_results(args.hour, _control_suffix(args))
    if args.print_only:
        print_saved(out, args.hour, _control_suffix(args), results)
        return
    facts = run_facts()
    out.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()
    t_all = time.perf_counter()
    print(
        f"bench_scale: {'hour' if args.hour else '10-minute'} case, {duration:.0f} s, out {out}; "
        f"{os.cpu_count()} cores, load average {load0[0]:.2f} / {load0[1]:.2f} / {load0[2]:.2f} (1/5/15 min)"
    )
    case = run_case(args, survey_spec(args, duration, step), out, floor=True)
    baseline = None
    if args.baseline > 0:
        print(f"\nshort survey for the accuracy baseline ({args.baseline:.0f} s)")
        baseline = run_case(
            args, survey_spec(args, args.baseline, step), out / f"baseline_{args.baseline:.0f}s", floor=False
        )
    tables = print_results(case, baseline, targets)
    load1 = os.getloadavg()
    wall = time.perf_counter() - t_all
    print(
        f"\nbench wall {wall:.0f} s; load average now {load1[0]:.2f} / {load1[1]:.2f} / "
        f"{load1[2]:.2f}: timings are contended when the load exceeds what this bench uses"
    )
    saved = {
        "hour": args.hour,
        "case": case,
        "baseline": baseline,
        "load_average": [load0, load1],
        "bench_wall_s": wall,
        "run": facts,
    }
    saved_path = out / f"bench_scale{_control_suffix(args)}.json"
    saved_path.write_text(json.dumps(saved, indent=1, default=str))
    print(f"all numbers: {saved_path}")
    if results:
        write_results(results, saved, tables)


def print_results(case: dict, baseline: dict | None, targets: Targets) -> Tables:
    out = Tables()
    checks = print_case(out, case, targets, baseline)
    if case["read_back"] is not None:
        rb = case["read_back"]
        out.paragraph(
            f"read back: {'ok' if not rb['problems'] else 'DIFFERENT: ' + '; '.join(rb['problems'])} "
            f"({rb['points']:,} points, {rb['seconds']:.0f} s; horizontal move of the correction: mean "
            f"{rb['moved_mean_m']:.3f} m, max {rb['moved_max_m']:.3f} m)"
        )
    if targets.min_points is not None and case["points"] < targets.min_points:
        scene = effective_scene(case["spec"])
        want = scene.scanner.profile_rate_hz * targets.min_points / case["points"] * 1.05
        out.paragraph(
            f"WARNING: the survey has {case['points']:,} points, fewer than the {targets.min_points:,} issue 6 "
            f"asks for a 10-minute survey: scene {scene.name!r} at {case['spec']['duration_s']:.0f} s is too "
            f"sparse. Use a denser scanner, e.g. --profile-rate-hz {math.ceil(want / 5) * 5:.0f}, or a denser "
            "scene TOML (--scene PATH)."
        )
    print_checks(out, checks)
    return out


def print_saved(out: Path, hour: bool, suffix: str = "", results: Path | None = None) -> None:
    """Print the tables of the run saved in OUT/bench_scale.json again, accuracy recomputed from its files
    (``suffix``: the run with control stems, OUT/bench_scale_controlN.json), and write them to ``results``."""
    path = out / f"bench_scale{suffix}.json"
    if not path.exists():
        raise SystemExit(f"{path} does not exist: run the benchmark into {out} first")
    saved = json.loads(path.read_text())
    case, baseline = saved["case"], saved.get("baseline")
    case["accuracy"] = accuracy(out / "survey", out / f"corrected{suffix}")
    if baseline:
        base_dir = out / f"baseline_{baseline['spec']['duration_s']:.0f}s"
        baseline["accuracy"] = accuracy(base_dir / "survey", base_dir / f"corrected{suffix}")
    hour = saved.get("hour", hour)
    load = saved.get("load_average")
    print(
        f"bench_scale (saved run in {out}): {'hour' if hour else '10-minute'} case, "
        f"{case['spec']['duration_s']:.0f} s"
        + (f"; load average at start {load[0][0]:.2f}, at end {load[1][0]:.2f}" if load else "")
    )
    tables = print_results(case, baseline, TARGETS_HOUR if hour else TARGETS_10MIN)
    saved = {**saved, "hour": hour, "case": case, "baseline": baseline}
    path.write_text(json.dumps(saved, indent=1, default=str))
    if results:
        write_results(results, saved, tables, rewritten=run_facts())


if __name__ == "__main__":
    main()
