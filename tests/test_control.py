"""Control stems: surveyed stem positions tied to the corrected stand (matching, the graph's ties, the
whole correction on the shipped sample, and the messages for bad control files)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist
from test_graph import _synthetic_survey

from forestslam.backend.association import AMBIGUOUS_STEM, NO_CONSENSUS, NO_STEM, OTHER_SIZE, match_control_stems
from forestslam.backend.graph import gtsam_poses, optimize
from forestslam.backend.landmarks import ControlPriors
from forestslam.cli import main
from forestslam.config import Config, ControlConfig, GraphConfig
from forestslam.io.stems_table import read_reference_stems
from forestslam.pipeline import correct

SAMPLE = Path(__file__).resolve().parents[1] / "sample_clouds" / "boreal_sample"
CONTROL_IDS = ("T00008", "T00012", "T00027", "T00045")  # spread over the sample plot, DBH >= 15 cm


# --- matching -----------------------------------------------------------------------------------------
def _stand(rng, n=30, spacing=3.0):
    xy = np.array([(i * spacing, j * spacing) for i in range(6) for j in range(5)], float)[:n]
    xy += rng.uniform(-0.8, 0.8, xy.shape)
    return xy, rng.uniform(0.15, 0.40, n)


def test_control_stems_find_the_stands_offset_and_tie_one_to_one():
    rng = np.random.default_rng(3)
    stem_xy, dbh = _stand(rng)
    offset = np.array([0.21, -0.13])  # the corrected block sits this far from the map
    control = np.array([0, 7, 18, 29])
    m = match_control_stems(stem_xy[control] + offset, dbh[control], stem_xy, dbh, ControlConfig())
    np.testing.assert_array_equal(m.stem, control)
    np.testing.assert_allclose(m.offset_m, offset, atol=1e-9)
    assert m.support == 4 and m.counts()["tied"] == 4


def test_a_neighbour_within_the_match_gate_leaves_the_control_stem_out():
    rng = np.random.default_rng(4)
    stem_xy, dbh = _stand(rng)
    stem_xy = np.vstack([stem_xy, stem_xy[7] + [0.10, 0.0]])  # a second stem 10 cm from tree 7, same size
    dbh = np.append(dbh, dbh[7])
    control = np.array([0, 7, 18, 29])
    m = match_control_stems(stem_xy[control] + [0.1, 0.1], dbh[control], stem_xy, dbh, ControlConfig())
    assert m.stem[1] == AMBIGUOUS_STEM
    np.testing.assert_array_equal(m.stem[[0, 2, 3]], control[[0, 2, 3]])


def test_a_control_stem_of_another_size_or_nowhere_near_is_not_tied():
    rng = np.random.default_rng(5)
    stem_xy, dbh = _stand(rng)
    control_xy = np.vstack([stem_xy[[0, 7, 18]], [[100.0, 100.0]]])
    control_dbh = np.append(dbh[[0, 7]], [dbh[18] + 0.2, 0.3])
    m = match_control_stems(control_xy, control_dbh, stem_xy, dbh, ControlConfig())
    assert list(m.stem[:2]) == [0, 7]
    assert m.stem[2] == OTHER_SIZE and m.stem[3] == NO_STEM


def test_control_stems_that_agree_on_no_offset_tie_nothing():
    stem_xy = np.array([[0.0, 0.0], [10.0, 0.0]])
    dbh = np.array([0.3, 0.3])
    # One says the block is 0.5 m east of the map, the other 0.5 m west: no two agree.
    m = match_control_stems(stem_xy + [[0.5, 0.0], [-0.5, 0.0]], dbh, stem_xy, dbh, ControlConfig())
    assert np.all(m.stem == NO_CONSENSUS) and np.all(np.isnan(m.offset_m))


def test_two_control_stems_on_one_stem_are_both_left_out():
    stem_xy = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    dbh = np.full(3, 0.3)
    control_xy = np.array([[0.0, 0.0], [0.05, 0.0], [10.0, 0.0], [20.0, 0.0]])
    m = match_control_stems(control_xy, np.full(4, 0.3), stem_xy, dbh, ControlConfig())
    assert list(m.stem) == [AMBIGUOUS_STEM, AMBIGUOUS_STEM, 1, 2]


# --- the graph ------------------------------------------------------------------------------------------
def test_ties_to_surveyed_stems_remove_the_offset_the_stems_cannot_see():
    rng = np.random.default_rng(1)
    truth, nav, constraints, stems, radius = _synthetic_survey(rng)
    # Add what stems cannot see: the whole survey 0.2 m off the map, as a GNSS with a common error puts it.
    block = np.array([0.20, -0.15, 0.0])
    nav = dataclasses.replace(nav, xyz_m=nav.xyz_m + block)
    init = constraints.landmark_init.copy()
    init[:, :2] += block[:2]
    constraints = dataclasses.replace(constraints, landmark_init=init)
    cfg = GraphConfig()

    def solve(c):
        result = optimize(nav, c, cfg, kernel_m=0.5, coarse=True)
        for kernel in (0.2, 0.05):
            result = optimize(nav, c, cfg, gtsam_poses(result.trajectory), result.landmarks, kernel_m=kernel)
        err = result.trajectory.xyz_m[c.node, :2] - truth.xyz_m[c.node, :2]
        return result, np.hypot(*err.mean(axis=0))

    _, offset_free = solve(constraints)
    tied = dataclasses.replace(
        constraints, control=ControlPriors(np.array([1, 6]), stems[[1, 6]], np.full(2, 0.01), 2.0)
    )
    result, offset_tied = solve(tied)
    assert offset_free > 0.15  # the block's offset: stems alone cannot see it
    assert offset_tied < 0.01
    assert result.stats["control_ties"] == 2
    np.testing.assert_allclose(result.landmarks[[1, 6], :2], stems[[1, 6]], atol=0.01)


# --- the whole correction on the sample -----------------------------------------------------------------
def _write_control(path: Path, ids=CONTROL_IDS, noise_m=0.01, extra_header="", extra=None, blunder=None) -> Path:
    ref = read_reference_stems(SAMPLE / "reference_stems.csv", origin_m=np.zeros(3))
    rng = np.random.default_rng(0)
    lines = ["id,x,y,dbh" + extra_header]
    for k, i in enumerate(ids):
        row = int(np.flatnonzero(ref.id == i)[0])
        x, y = ref.xy_m[row] + rng.normal(0, noise_m, 2) + (blunder if k == 0 and blunder is not None else 0.0)
        lines.append(f"{i},{x:.3f},{y:.3f},{ref.dbh_m[row]:.4f}" + (extra[k] if extra else ""))
    path.write_text("\n".join(lines) + "\n")
    return path


def _error_on_other_stems(result) -> tuple[float, int]:
    ref = read_reference_stems(SAMPLE / "reference_stems.csv", origin_m=result.frontend.origin_m)
    keep = ~np.isin(ref.id, CONTROL_IDS) & (ref.dbh_m >= 0.10)
    d = cdist(result.stems.xy_m, ref.xy_m[keep])
    r, c = linear_sum_assignment(np.where(d < 0.5, d, 1e6))
    ok = d[r, c] < 0.5
    return float(d[r, c][ok].mean()), int(ok.sum())


@pytest.fixture(scope="module")
def sample_with_and_without_control(tmp_path_factory):
    root = tmp_path_factory.mktemp("control")
    control = _write_control(root / "control.csv")
    plain = correct(SAMPLE / "survey.laz", SAMPLE / "trajectory.csv")
    tied = correct(SAMPLE / "survey.laz", SAMPLE / "trajectory.csv", control_path=control)
    return plain, tied


def test_control_stems_hold_the_sample_stand_where_they_were_surveyed(sample_with_and_without_control):
    plain, tied = sample_with_and_without_control
    rep = tied.report()["control"]
    assert rep["tied"] == 4 and set(rep["status"].values()) == {"tied"}
    assert tied.backend.rounds[-1].graph["control_ties"] == 4
    residual = rep["residual_at_1_3m_after"]
    assert residual["matched"] == 4 and residual["mean_m"] < 0.02
    # Measured: the other 42 stems 1.56 -> 0.81 cm mean error (the stand's 1 cm offset removed).
    err_plain, n_plain = _error_on_other_stems(plain)
    err_tied, n_tied = _error_on_other_stems(tied)
    assert n_tied >= n_plain - 1
    assert err_tied < 0.8 * err_plain
    assert plain.report()["control"] is None
    # Without control stems the report says how well the GNSS places the stand; the sample's true
    # common offset (measured 1.0 cm) lies within 2 sigma of it.
    placed = plain.report()["verdict"]["absolute_reference"]
    assert 0.003 < min(placed["stand_shift_sigma_m"]) <= max(placed["stand_shift_sigma_m"]) < 0.05
    assert 0.001 < placed["stand_turn_sigma_deg"] < 0.2 and "posterior 1-sigma" in placed["placement"]
    absolute = tied.report()["verdict"]["absolute_reference"]
    assert absolute["control_stems_tied"] == 4 and "held by 4 control stem(s)" in absolute["summary"]
    assert rep["residual_at_1_3m_after"]["beyond_3_sigma"] == []


def test_a_blunder_in_one_control_stem_is_named_and_bends_the_stand_little(tmp_path, sample_with_and_without_control):
    plain, _ = sample_with_and_without_control
    # T00008 surveyed 9 cm off (a wrong prism offset): within the match gate, so it is tied; Huber
    # keeps its pull small, and the report names it.
    control = _write_control(tmp_path / "control.csv", blunder=np.array([0.09, 0.0]))
    result = correct(SAMPLE / "survey.laz", SAMPLE / "trajectory.csv", control_path=control)
    rep = result.report()["control"]
    assert rep["tied"] == 4
    assert rep["residual_at_1_3m_after"]["beyond_3_sigma"] == ["T00008"]
    assert "T00008 still more than 3 sigma off" in rep["summary"]
    err_plain, _ = _error_on_other_stems(plain)
    err, _ = _error_on_other_stems(result)
    assert err < err_plain + 0.005


def test_with_min_ties_2_a_single_tie_is_not_applied(tmp_path):
    # T00008 as surveyed, and a second stem 3 m from any tree: one tie found, none applied.
    control = _write_control(tmp_path / "control.csv", ids=("T00008", "T00012"), blunder=np.array([0.0, 0.0]))
    text = control.read_text().splitlines()
    x, y = (float(v) for v in text[2].split(",")[1:3])
    text[2] = f"T00012,{x + 3.0:.3f},{y:.3f},{text[2].split(',')[3]}"
    control.write_text("\n".join(text) + "\n")
    cfg = dataclasses.replace(Config(), control=dataclasses.replace(ControlConfig(), min_ties=2))
    result = correct(SAMPLE / "survey.laz", SAMPLE / "trajectory.csv", config=cfg, control_path=control)
    rep = result.report()["control"]
    assert rep["tied"] == 0 and rep["ties_found"] == 1
    assert rep["status"]["T00008"] == "too few ties"
    assert "fewer than control.min_ties = 2: none applied" in rep["summary"]
    assert result.backend.rounds[-1].graph["control_ties"] == 0


def test_the_shipped_control_example_holds_four_reference_stems_within_a_few_centimetres():
    example = read_reference_stems(SAMPLE.parent / "control_stems_example.csv", origin_m=np.zeros(3))
    ref = read_reference_stems(SAMPLE / "reference_stems.csv", origin_m=np.zeros(3))
    rows = [int(np.flatnonzero(ref.id == i)[0]) for i in example.id]
    assert tuple(example.id) == CONTROL_IDS
    assert np.hypot(*(example.xy_m - ref.xy_m[rows]).T).max() < 0.04
    np.testing.assert_allclose(example.dbh_m, ref.dbh_m[rows], atol=1e-4)


# --- the command line -----------------------------------------------------------------------------------
def _run(tmp_path, control: Path, capsys) -> tuple[int, str, str, Path]:
    out = tmp_path / "out"
    code = main(
        [
            "correct",
            str(SAMPLE / "survey.laz"),
            "--trajectory",
            str(SAMPLE / "trajectory.csv"),
            "--out",
            str(out),
            "--control",
            str(control),
        ]
    )
    captured = capsys.readouterr()
    return code, captured.out, captured.err, out


@pytest.mark.parametrize(
    "case, content, expected",
    [
        ("no dbh column", "id,x,y\nA,385010.0,6790010.0\n", "lacks the required column(s) dbh"),
        ("far outside", "id,x,y,dbh\nA,385010.0,6790010.0,0.3\nB,395010.0,6790010.0,0.3\n", "line 3: stem 'B'"),
        ("negative sigma", "id,x,y,dbh,sigma_xy\nA,385010.0,6790010.0,0.3,-0.02\n", "line 2: sigma_xy '-0.02'"),
    ],
)
def test_a_bad_control_file_is_refused_before_the_correction_starts(tmp_path, capsys, case, content, expected):
    control = tmp_path / "control.csv"
    control.write_text(content)
    before = control.read_bytes()
    code, _, err, out = _run(tmp_path, control, capsys)
    assert code == 2, case + err
    assert err.strip().splitlines()[-1].startswith("error: ") and expected in err, err
    assert "Traceback" not in err
    assert not out.exists()
    assert control.read_bytes() == before


def test_control_stems_on_the_command_line_are_reported(tmp_path, capsys):
    control = _write_control(tmp_path / "control.csv", extra_header=",sigma_xy", extra=[",0.01"] * 4)
    before = control.read_bytes()
    code, printed, err, out = _run(tmp_path, control, capsys)
    assert code == 0, err
    assert "control stems: 4 of 4 tied" in printed, printed
    report = json.loads((out / "report.json").read_text())
    assert report["control"]["tied"] == 4 and report["control"]["file"] == str(control)
    assert control.read_bytes() == before
    # A reference that holds the control stems is no independent check of them: the report says so.
    code = main(["report", str(out), "--reference", str(SAMPLE / "reference_stems.csv")])
    printed = capsys.readouterr().out
    assert code == 0
    assert "4 reference stem(s) (T00008, T00012, T00027, T00045) were control stems" in printed, printed
    html = (out / "report.html").read_text()
    assert "<h2>Control stems</h2>" in html and "<td class='l'>T00045</td><td class='l'>tied</td>" in html
