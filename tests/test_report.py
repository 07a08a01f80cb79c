"""Accuracy reports: numbers checked against an independent computation from the files, bad references
named by row, the report rebuilt from a folder, one self-contained HTML page."""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

import forestslam
from forestslam.cli import main
from forestslam.errors import ConfigError, ForestSlamError, InputFormatError
from forestslam.io.stems_table import check_stems_in_extent, read_reference_stems
from forestslam.report import ReportParams, match_stems, stem_accuracy
from forestslam.report.figures import RenderUnavailable, slice_3d_png

GATE_M, LIMIT_M = 0.5, 0.10


@pytest.fixture(scope="module")
def run(report_run):
    """(survey folder, output folder) of one survey corrected through the CLI with a reference and a truth."""
    return report_run


def accuracy(out: Path) -> dict:
    return json.loads((out / "report.json").read_text())["accuracy"]


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# --- the independent computation: csv module, numpy, a dense assignment ---------------------------------
def read_csv(path: Path) -> dict[str, list[str]]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: [r[k] for r in rows] for k in rows[0]}


def dense_match(det_xy, ref_xy, gate):
    """Most pairs within the gate, then the least summed distance: a dense matrix, out-of-gate pairs costly."""
    d = np.sqrt(((det_xy[:, None, :] - ref_xy[None, :, :]) ** 2).sum(axis=2))
    r, c = linear_sum_assignment(np.where(d < gate, d, 1e6))
    ok = d[r, c] < gate
    return r[ok], c[ok]


def expected_stats(stems_csv: Path, ref: dict) -> dict:
    det = read_csv(stems_csv)
    det_xy = np.column_stack([np.array(det["x"], float), np.array(det["y"], float)])
    det_dbh = np.array(det["dbh"], float)
    ref_xy = np.column_stack([np.array(ref["x"], float), np.array(ref["y"], float)])
    ref_dbh = np.array(ref["dbh"], float)
    i, j = dense_match(det_xy, ref_xy, GATE_M)
    dxy = det_xy[i] - ref_xy[j]
    e = np.hypot(dxy[:, 0], dxy[:, 1])
    de = det_dbh[i] - ref_dbh[j]
    counted = ref_dbh >= LIMIT_M
    return {
        "pairs": {det["id"][a]: ref["id"][b] for a, b in zip(i, j)},
        "completeness": np.count_nonzero(counted[j]) / np.count_nonzero(counted),
        "correctness": len(i) / len(det_xy),
        "mean": e.mean(),
        "rmse": np.sqrt(np.mean(e**2)),
        "bias_dx": dxy[:, 0].mean(),
        "bias_dy": dxy[:, 1].mean(),
        "dbh_rmse_m": np.sqrt(np.mean(de**2)),
        "dbh_bias_m": de.mean(),
        "dbh_rmse_pct": 100 * np.sqrt(np.mean(de**2)) / ref_dbh[j].mean(),
        "class_20_30_completeness": (
            np.count_nonzero((ref_dbh[j] >= 0.2) & (ref_dbh[j] < 0.3))
            / np.count_nonzero((ref_dbh >= 0.2) & (ref_dbh < 0.3))
        ),
    }


def read_traj(path: Path) -> dict[str, np.ndarray]:
    table = read_csv(path)
    return {k: np.array(v, float) for k, v in table.items()}


def wrap(a):
    return (a + 180.0) % 360.0 - 180.0


# --- the report against the independent computation ---------------------------------------------------
def test_correct_with_reference_writes_every_report_file(run):
    root, out = run
    for name in ("report.html", "report.json", "stems.csv", "stems_input.csv", "stems.geojson", "report_data.npz"):
        assert (out / name).is_file(), name
    acc = accuracy(out)
    assert acc["schema"] == 1 and acc["parameters"]["gate_m"] == GATE_M
    assert set(acc["trajectory"]) == {"correction", "error"}
    assert acc["stems"]["after"]["by_dbh_class"][0]["label"] == "10–20 cm"
    assert (out / "stems.csv").read_text().splitlines()[0].endswith("ref_id,dx,dy,error_m,dbh_error_m")
    assert (out / "report_data.npz").stat().st_size < 1_000_000
    geo = json.loads((out / "stems.geojson").read_text())
    assert geo["crs"]["properties"]["name"].endswith("3067")
    assert {"ref_id", "dx", "dy", "error_m", "dbh_error_m"} <= set(geo["features"][0]["properties"])


@pytest.mark.parametrize("when, table", [("before", "stems_input.csv"), ("after", "stems.csv")])
def test_stem_numbers_agree_with_an_independent_computation(run, when, table):
    root, out = run
    ref = read_csv(root / "reference_stems.csv")
    want = expected_stats(out / table, ref)
    got = accuracy(out)["stems"][when]
    assert got["matched_detected"] == len(want["pairs"]) > 3
    for key in ("completeness", "correctness"):
        assert got[key] == pytest.approx(want[key], abs=1e-6), key
    for key in ("mean", "rmse", "bias_dx", "bias_dy"):
        assert got["position_m"][key] == pytest.approx(want[key], abs=1e-6), key
    for key in ("rmse_m", "bias_m", "rmse_pct"):
        assert got["dbh"][key] == pytest.approx(want[f"dbh_{key}"], abs=1e-5), key
    twenties = next(c for c in got["by_dbh_class"] if c["label"] == "20–30 cm")
    assert twenties["completeness"] == pytest.approx(want["class_20_30_completeness"], abs=1e-6)
    # The per-stem columns name the same pairs.
    rows = read_csv(out / table)
    assert {i: r for i, r in zip(rows["id"], rows["ref_id"]) if r} == want["pairs"]


def test_correction_improves_the_stems_on_the_simulated_survey(run):
    _, out = run
    s = accuracy(out)["stems"]
    assert s["after"]["position_m"]["rmse"] < s["before"]["position_m"]["rmse"]
    d = accuracy(out)["double_stems"]
    assert d["stems"] >= 2 and d["after"]["median"] < 0.5 * d["before"]["median"]


def test_trajectory_numbers_agree_with_an_independent_computation(run):
    root, out = run
    nav, cor, truth = (
        read_traj(p) for p in (root / "trajectory.csv", out / "trajectory_corrected.csv", root / "truth_trajectory.csv")
    )
    np.testing.assert_allclose(nav["time"], truth["time"], rtol=0, atol=1e-6)  # the simulator's shared clock
    np.testing.assert_allclose(nav["time"], cor["time"], rtol=0, atol=1e-6)
    acc = accuracy(out)["trajectory"]
    for name, t in (("before", nav), ("after", cor)):
        h = np.hypot(t["x"] - truth["x"], t["y"] - truth["y"])
        got = acc["error"]["all"][name]
        assert got["poses"] == len(h)
        assert got["horizontal_m"]["rmse"] == pytest.approx(np.sqrt(np.mean(h**2)), abs=2e-6)
        assert got["horizontal_m"]["max"] == pytest.approx(h.max(), abs=2e-6)
        assert got["vertical_m"]["p95"] == pytest.approx(np.percentile(np.abs(t["z"] - truth["z"]), 95), abs=2e-6)
        assert got["heading_deg"]["rmse"] == pytest.approx(
            np.sqrt(np.mean(wrap(t["yaw"] - truth["yaw"]) ** 2)), abs=1e-5
        )
    shift = np.hypot(cor["x"] - nav["x"], cor["y"] - nav["y"])
    assert acc["correction"]["horizontal_m"]["mean"] == pytest.approx(shift.mean(), abs=2e-6)
    assert acc["correction"]["horizontal_m"]["p95"] == pytest.approx(np.percentile(shift, 95), abs=2e-6)
    assert acc["error"]["in_stand"]["after"]["poses"] < len(shift)
    assert len(acc["correction"]["series"]["time_s"]) == len(acc["correction"]["series"]["gnss_sigma_horizontal_m"])


class _Links(HTMLParser):
    def __init__(self):
        super().__init__()
        self.urls, self.images = [], 0

    def handle_starttag(self, tag, attrs):
        self.images += tag == "img"
        self.urls += [v for k, v in attrs if k in ("src", "href", "srcset", "data", "poster") and v is not None]


def test_report_html_is_self_contained(run):
    _, out = run
    page = (out / "report.html").read_text(encoding="utf-8")
    links = _Links()
    links.feed(page)
    assert links.images >= 5  # stem map, histograms, slices, 3D, correction, error
    assert links.urls and all(u.startswith("data:image/png;base64,") for u in links.urls)
    assert "@import" not in page and "url(" not in page and "<script" not in page
    assert "Hungarian" in page and "numpy" in page and "gtsam" in page  # method and versions in plain sight


# --- rebuilding from the folder ------------------------------------------------------------------------
def copy_of(out: Path, tmp_path: Path) -> Path:
    """A copy of the output folder, so a test that rewrites it leaves the others theirs."""
    import shutil

    return Path(shutil.copytree(out, tmp_path / "copy"))


def test_report_command_rebuilds_html_and_json(run, tmp_path, capsys):
    root, original = run
    before = accuracy(original)
    out = copy_of(original, tmp_path)
    (out / "report.html").unlink()
    report = json.loads((out / "report.json").read_text())
    del report["accuracy"]
    (out / "report.json").write_text(json.dumps(report))
    code = main(
        [
            "report",
            str(out),
            "--reference",
            str(root / "reference_stems.csv"),
            "--truth-trajectory",
            str(root / "truth_trajectory.csv"),
        ]
    )
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "completeness" in captured.out and (out / "report.html").is_file()
    after = accuracy(out)
    assert after["stems"] == before["stems"] and after["trajectory"] == before["trajectory"]
    assert json.loads((out / "report.json").read_text())["rounds"]  # the correction's own report is kept


def test_api_with_other_parameters_and_no_3d_renderer(run, tmp_path, monkeypatch):
    root, original = run
    out = copy_of(original, tmp_path)

    def no_renderer(*args, **kwargs):
        raise RenderUnavailable("pyvista could not render off screen on this machine (test)")

    monkeypatch.setattr("forestslam.report.figures.slice_3d_png", no_renderer)
    params = ReportParams(gate_m=0.3, dbh_class_edges_m=(0.1, 0.25), arrow_scale=3.0)
    rep = forestslam.accuracy_report(out, reference=root / "reference_stems.csv", params=params)
    assert isinstance(rep, forestslam.AccuracyReport)
    with pytest.raises(dataclasses.FrozenInstanceError):
        rep.warnings = ()
    d = rep.to_dict()
    assert accuracy(out)["parameters"] == d["parameters"]
    assert d["parameters"]["gate_m"] == 0.3 and d["parameters"]["dbh_class_labels"] == ["10–25 cm", "≥25 cm"]
    assert d["figures"]["stem_map"]["arrow_scale"] == 3.0 and not d["figures"]["slice_3d"]["rendered"]
    assert "trajectory_error" not in rep.figures and "error" not in d["trajectory"]
    assert any("3D view was left out" in w for w in rep.warnings)
    assert any("No truth trajectory" in w for w in rep.warnings)
    assert "3D view was left out" in (out / "report.html").read_text(encoding="utf-8")
    assert rep.after.overall.position.max_m < 0.3
    errors = [float(e) for e in read_csv(out / "stems.csv")["error_m"] if e != "nan"]
    assert len(errors) == len(rep.after.match) and max(errors) < 0.3


def test_3d_renderer_failure_is_a_plain_message(monkeypatch):
    monkeypatch.setattr("sys.executable", "/bin/false")
    with pytest.raises(RenderUnavailable, match="could not render off screen"):
        slice_3d_png(np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3, np.int64), ["pass 1 (t = 0 s)"])


# --- bad references ------------------------------------------------------------------------------------
def _bad_reference(root: Path, tmp_path: Path, how: str) -> tuple[Path, str]:
    lines = (root / "reference_stems.csv").read_text().splitlines()
    header = lines[0].split(",")
    rows = [ln.split(",") for ln in lines[1:]]
    x = header.index("x")
    if how == "missing column":
        keep = [j for j, h in enumerate(header) if h != "dbh"]
        lines = [",".join(f[j] for j in keep) for f in [header, *rows]]
        words = "lacks the required column(s) dbh"
    elif how == "non-numeric":
        rows[2][x] = "38501x.5"
        lines = [lines[0], *(",".join(r) for r in rows)]
        words = "line 4, column 'x' has '38501x.5'"
    elif how == "duplicate id":
        rows[4][0] = rows[1][0]
        lines = [lines[0], *(",".join(r) for r in rows)]
        words = "on line 6 repeats the id of line 3"
    else:  # a stem 5 km away: a typo in the easting
        rows[3][x] = f"{float(rows[3][x]) + 5000:.3f}"
        lines = [lines[0], *(",".join(r) for r in rows)]
        words = f"line 5: stem '{rows[3][0]}'"
    path = tmp_path / "bad_reference.csv"
    path.write_text("\n".join(lines) + "\n")
    return path, words


@pytest.mark.parametrize("how", ["missing column", "non-numeric", "duplicate id", "far outside"])
def test_bad_reference_is_named_by_row_and_changes_nothing(run, tmp_path, capsys, how):
    root, out = run
    bad, words = _bad_reference(root, tmp_path, how)
    kept = sha(out / "report.json"), sha(out / "stems.csv")
    with pytest.raises(InputFormatError) as info:
        forestslam.accuracy_report(out, reference=bad)
    assert words in str(info.value) and str(bad) in str(info.value)
    assert isinstance(info.value, ForestSlamError)
    capsys.readouterr()
    assert main(["report", str(out), "--reference", str(bad)]) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err
    assert (sha(out / "report.json"), sha(out / "stems.csv")) == kept


def test_correct_checks_the_reference_before_the_long_work(run, tmp_path, capsys):
    root, _ = run
    bad, words = _bad_reference(root, tmp_path, "far outside")
    out = tmp_path / "never"
    code = main(
        [
            "correct",
            str(root / "survey.laz"),
            "--trajectory",
            str(root / "trajectory.csv"),
            "--out",
            str(out),
            "--reference",
            str(bad),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and words in err and "Traceback" not in err
    assert "m outside the extent of survey.laz" in err
    assert not (out / "corrected.laz").exists()


def test_report_on_a_folder_that_is_not_one(tmp_path, capsys):
    assert main(["report", str(tmp_path), "--reference", str(tmp_path / "r.csv")]) == 2
    err = capsys.readouterr().err
    assert "no report.json" in err and "Traceback" not in err


# --- metrics with exactly known answers ----------------------------------------------------------------
def test_matching_prefers_more_pairs_then_shorter_ones():
    # Greedy nearest-first would pair detected 0 with reference 0 (0.1 m) and leave detected 1 unmatched.
    det = np.array([[0.0, 0.0], [0.45, 0.0], [10.0, 10.0]])
    ref = np.array([[0.1, 0.0], [-0.3, 0.0], [10.0, 10.6]])
    m = match_stems(det, ref, gate_m=0.5)
    assert m.detected.tolist() == [0, 1] and m.reference.tolist() == [1, 0]
    np.testing.assert_allclose(m.distance_m, [0.3, 0.35], atol=1e-12)
    assert len(match_stems(det, ref, gate_m=0.05)) == 0
    assert len(match_stems(np.empty((0, 2)), ref)) == 0


def test_stem_accuracy_on_a_known_layout():
    ref_xy = np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0], [15.0, 0.0]])
    ref_dbh = np.array([0.15, 0.25, 0.45, 0.05])  # the last is below the detection limit
    det_xy = np.array([[0.24, 0.32], [5.0, -0.2], [15.1, 0.0], [30.0, 0.0]])
    det_dbh = np.array([0.16, 0.24, 0.06, 0.3])
    acc = stem_accuracy(det_xy, det_dbh, ref_xy, ref_dbh)
    o = acc.overall
    assert (o.reference, o.matched_reference, o.detected, o.matched_detected) == (3, 2, 4, 3)
    assert o.completeness == pytest.approx(2 / 3) and o.correctness == pytest.approx(0.75)
    assert o.commission == pytest.approx(0.25)
    assert o.position.mean_m == pytest.approx((0.4 + 0.2 + 0.1) / 3)
    assert o.position.bias_dx_m == pytest.approx(0.34 / 3) and o.position.bias_dy_m == pytest.approx(0.12 / 3)
    assert o.dbh.bias_m == pytest.approx(0.01 / 3) and o.dbh.rmse_m == pytest.approx(0.01)
    labels = [c.label for c in acc.by_class]
    assert labels == ["10–20 cm", "20–30 cm", "30–40 cm", "≥40 cm"]
    assert acc.by_class[3].completeness == 0.0 and acc.by_class[2].reference == 0
    assert np.isnan(acc.dx_m[3]) and acc.dx_m[0] == pytest.approx(0.24)


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"gate_m": 0.0}, "gate_m = 0.0"),
        ({"dbh_class_edges_m": (0.3, 0.2)}, "dbh_class_edges_m"),
        ({"arrow_scale": -1.0}, "arrow_scale"),
    ],
)
def test_report_parameters_are_checked(kwargs, words):
    with pytest.raises(ConfigError, match=words.replace("(", r"\(")):
        ReportParams(**kwargs)


def test_stem_outside_the_extent_names_its_line(tmp_path):
    path = tmp_path / "ref.csv"
    path.write_text("id,x,y,dbh\na,385010,6790010,0.2\nb,385020,6790015,0.3\nc,6790020,385020,0.25\n")
    table = read_reference_stems(path)
    with pytest.raises(InputFormatError, match=r"line 4: stem 'c' at \(6790020.00, 385020.00\)"):
        check_stems_in_extent(table, path, [385000, 6790000], [385040, 6790030], margin_m=10.0)
    first_two = dataclasses.replace(
        table, id=table.id[:2], xy_m=table.xy_m[:2], dbh_m=table.dbh_m[:2], line=table.line[:2]
    )
    check_stems_in_extent(first_two, path, [385000, 6790000], [385040, 6790030], margin_m=10.0)  # no error
