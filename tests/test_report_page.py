"""The report page shows what its captions say (issue 16.19), checked on what is drawn, not on pixels: the
figures' matplotlib objects, what the 3D renderer is sent, report.json's figure numbers and the HTML.

- the 3D view: one colour per pass (the 2D figure's passes and colours) in a legend, axes in metres, no
  continuous time colour bar;
- the DBH-class table: the unit with each number, and an undefined value says why (no "50 → – %", no "→ –");
- the stem map marks the reference stems missed before the correction;
- the in-stand shading of the trajectory plots is visible.
"""

from __future__ import annotations

import doctest
import io
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import forestslam
from forestslam.io.stems_table import read_reference_stems
from forestslam.report import html as page
from forestslam.report.figures import slices
from forestslam.report.folder import read_run_folder


def _accuracy(out: Path) -> dict:
    return json.loads((out / "report.json").read_text())["accuracy"]


def _figure_section(html: str, name: str) -> str:
    found = re.search(rf"<figure id='{name}'>(.*?)</figure>", html, flags=re.S)
    assert found, f"no {name} figure on the page"
    return found.group(1)


def _class_cells(html: str) -> list[str]:
    """The cells of the DBH-class table, tags removed."""
    table = re.search(r"By DBH class.*?<table>(.*?)</table>", html, flags=re.S)
    assert table
    return [re.sub(r"<[^>]+>", "", c) for c in re.findall(r"<td[^>]*>(.*?)</td>", table.group(1))]


@pytest.fixture(scope="module")
def drawn(report_run, tmp_path_factory) -> dict:
    """The report rebuilt on a copy of the run whose input stems miss one matched stem, every 2D figure
    object kept as drawn; and the original run (rendered in 3D)."""
    root, original = report_run
    out = Path(shutil.copytree(original, tmp_path_factory.mktemp("page") / "copy"))
    lines = (out / "stems_input.csv").read_text().splitlines(keepends=True)
    ref_col = lines[0].strip().split(",").index("ref_id")
    k = next(i for i, ln in enumerate(lines[1:], 1) if ln.strip().split(",")[ref_col])
    missed_id = lines[k].strip().split(",")[ref_col]
    (out / "stems_input.csv").write_text("".join(lines[:k] + lines[k + 1 :]))
    figures: dict[str, object] = {}

    def keeping(name):
        def png(fig):
            figures.setdefault(name, []).append(fig)
            return b"\x89PNG fake"

        return png

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("forestslam.report.figures.stem_map.png_bytes", keeping("stem_map"))
        mp.setattr("forestslam.report.figures.series.png_bytes", keeping("series"))
        forestslam.accuracy_report(
            out, reference=root / "reference_stems.csv", truth_trajectory=root / "truth_trajectory.csv", render_3d=False
        )
    return {"root": root, "original": original, "copy": out, "missed_id": missed_id, "figures": figures}


def _check_3d_view(d: dict) -> None:
    acc = _accuracy(d["original"])
    s3d, first = acc["figures"]["slice_3d"], acc["figures"]["slice_examples"][0]
    assert s3d["rendered"] and s3d["colour"] == "pass" and s3d["axes_unit"] == "m"
    assert s3d["legend"] == [f"pass {p + 1} (t = {t:.0f} s)" for p, t in enumerate(first["pass_start_s"])]
    assert sum(s3d["points_per_pass"]) == s3d["points"] and min(s3d["points_per_pass"]) > 0
    caption = _figure_section((d["original"] / "report.html").read_text(encoding="utf-8"), "slice_3d")
    assert "one colour per pass" in caption and "metres" in caption and "time since" not in caption


def _check_class_table(d: dict) -> None:
    for out in (d["original"], d["copy"]):
        cells = _class_cells((out / "report.html").read_text(encoding="utf-8"))
        assert cells and not [c for c in cells if "→ –" in c or re.search(r"– (%|cm)", c)], cells
        assert any(re.fullmatch(r"\d+ % → \d+ %", c) for c in cells), cells


def _check_missed_before(d: dict) -> None:
    numbers = _accuracy(d["copy"])["figures"]["stem_map"]
    assert numbers["not_found_before_id"] == [d["missed_id"]] and numbers["not_found_after_id"] == []
    (fig,) = d["figures"]["stem_map"]
    label = "reference stem not found before correction"
    marked = [c for ax in fig.axes for c in ax.collections if c.get_label() == label]
    assert len(marked) == 1 and len(marked[0].get_offsets()) == 1
    run = read_run_folder(d["copy"])
    ref = read_reference_stems(d["root"] / "reference_stems.csv", origin_m=run.origin_m)
    where = ref.xy_m[list(ref.id).index(d["missed_id"])]
    np.testing.assert_allclose(marked[0].get_offsets()[0], where, atol=1e-6)
    caption = _figure_section((d["copy"] / "report.html").read_text(encoding="utf-8"), "stem_map")
    assert "not found before the correction" in caption


def _check_in_stand_shading(d: dict) -> None:
    figs = d["figures"]["series"]
    assert len(figs) == 2  # the correction and the errors against the truth
    for fig in figs:
        spans = [p for ax in fig.axes for p in ax.patches if p.get_facecolor()[1] > 0.5]  # the green spans
        assert spans and min(p.get_alpha() for p in spans) >= 0.2
        labels = [t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts()]
        assert "platform inside the stand" in labels


PAGE = [
    ("3D view: a colour and legend entry per pass, axes in metres", _check_3d_view),
    ("DBH classes: unit with each number, undefined values say why", _check_class_table),
    ("stem map: reference stems missed before the correction", _check_missed_before),
    ("trajectory plots: the in-stand shading is visible", _check_in_stand_shading),
]


@pytest.mark.parametrize("check", [c for _, c in PAGE], ids=[w for w, _ in PAGE])
def test_the_report_page_shows_what_it_says(drawn, check):
    check(drawn)


def test_the_3d_renderer_is_sent_passes_colours_and_labels_not_times(monkeypatch):
    sent = {}

    def renderer(args, input, **kwargs):
        sent.update(np.load(io.BytesIO(input)))
        return subprocess.CompletedProcess(args, 0, b"\x89PNG fake", b"")

    monkeypatch.setattr(slices.subprocess, "run", renderer)
    ex = _example(pass_start_s=[10.0, 70.0])
    passes, labels = slices.passes_of_points(ex, np.array([9.0, 11.0, 69.0, 80.0]))
    slices.slice_3d_png(np.zeros((4, 3)), np.ones((4, 3)), passes, labels)
    assert sent["pass_of_point"].tolist() == [0, 0, 1, 1] and "time" not in sent
    assert sent["labels"].tolist() == ["pass 1 (t = 10 s)", "pass 2 (t = 70 s)"]
    np.testing.assert_allclose(sent["colours"], [slices.pass_colour(0), slices.pass_colour(1)])
    assert doctest.testmod(slices).failed == 0


def _example(pass_start_s):
    zeros3, zeros2 = np.zeros((0, 3)), np.zeros((0, 2))
    return slices.ExampleStem(
        1, np.zeros(2), 0.1, zeros3, zeros3, np.zeros(0, np.int64), zeros2, zeros2, zeros3, np.array(pass_start_s)
    )


def _class(reference, detected, completeness=None, correctness=None, rmse=None, dbh=None):
    return {
        "label": "≥40 cm",
        "reference": reference,
        "detected": detected,
        "completeness": completeness,
        "correctness": correctness,
        "position_m": {"rmse": rmse},
        "dbh": {"rmse_m": dbh, "bias_m": dbh},
    }


CLASS_ROWS = [
    # (before class or None: no input stems, after class, the row's cells after the reference count)
    (_class(2, 2, 1.0, 0.5, 0.2, 0.01), _class(2, 2, 1.0, 1.0, 0.01, 0.004), ["100 % → 100 %", "50 % → 100 %"]),
    (_class(2, 2, 0.5, 0.5, 0.2, 0.01), _class(2, 0, 0), ["50 % → 0 %", "50 % → none detected", "20.0 → none matched"]),
    (_class(0, 1, None, 0.0), _class(0, 1, None, 0.0), ["no reference stem", "0 % → 0 %", "none matched"]),
    (_class(0, 0), _class(0, 0), [page._NO_STEM]),
    (None, _class(2, 2, 1.0, 1.0, 0.01, 0.004), ["– → 100 %", "– → 100 %", "– → 1.0"]),
    (None, _class(0, 0), [page._NO_STEM]),
]


@pytest.mark.parametrize("before, after, cells", CLASS_ROWS)
def test_a_dbh_class_cell_carries_its_unit_and_says_why_a_value_is_missing(before, after, cells):
    html = page._class_table(None if before is None else {"by_dbh_class": [before]}, {"by_dbh_class": [after]})
    got = [re.sub(r"<[^>]+>", "", c) for c in re.findall(r"<td[^>]*>(.*?)</td>", html)][2:]
    assert got[: len(cells)] == cells, got
    assert not [c for c in got if "→ –" in c or re.search(r"– (%|cm)", c)], got
