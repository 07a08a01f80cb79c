"""report.html: one self-contained page (inline CSS, figures as base64 PNG ``data:`` URIs, no links out)."""

from __future__ import annotations

import base64
import html
import json
from typing import Any, Mapping

CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; margin: 2em auto; max-width: 1100px;
       color: #222; line-height: 1.45; padding: 0 1em; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; } h2 { font-size: 1.25em; margin-top: 2em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.6em 0 1em; font-size: 0.92em; }
th, td { border: 1px solid #d4d4d4; padding: 0.25em 0.6em; text-align: right; }
th { background: #f2f2f2; } td.l, th.l { text-align: left; }
.better { color: #1b7a1b; } .worse { color: #b03a2e; }
.warn { background: #fff6e0; border-left: 4px solid #e6a100; padding: 0.5em 0.9em; margin: 0.4em 0; }
figure { margin: 1em 0 2em; } figure img { max-width: 100%; border: 1px solid #e4e4e4; }
figcaption { font-size: 0.9em; color: #444; margin-top: 0.3em; }
.muted { color: #666; font-size: 0.9em; } code { background: #f4f4f4; padding: 0 0.2em; }
"""

CAPTIONS = {
    "stem_map": "Reference stems (circles, size ∝ DBH) with the detected stems' position errors before (orange) "
    "and after (blue) the correction, drawn exaggerated by the stated factor around each reference stem; "
    "an arrow pointing into its circle is an improvement. Dashed orange circles: reference stems not found "
    "before the correction; red squares: not found after it; crosses: detected stems without a reference stem "
    "within the gate (orange before, red after).",
    "error_histograms": "Matched stems' horizontal position errors and DBH errors (detected − reference), "
    "before and after the correction, in the same bins.",
    "correction": "How far the correction moved the trajectory (corrected − input) over time, against the 1-σ "
    "the GNSS-IMU solution reports for itself; green: the platform inside the stand.",
    "trajectory_error": "Errors of the input and the corrected trajectory against the truth; green: the platform "
    "inside the stand (within the convex hull of the reference stems).",
    "slice_examples": "Points of the breast-height slice of the stems with the largest pass-to-pass offset, one "
    "colour per pass, before and after the correction. Dashed: the stems the uncorrected cloud "
    "gave here; solid: the stem of the corrected cloud; crosses: each pass's circle centre.",
    "slice_3d": "The breast-height slice around the first example stem, before and after, one colour per pass "
    "(the passes and colours of the double-stem figure, named in the legend with their start time; axes in "
    "metres): offset copies of a stem merge into one.",
}
TITLES = {
    "stem_map": "Stem map",
    "error_histograms": "Error distributions",
    "correction": "Trajectory correction",
    "trajectory_error": "Trajectory error against the truth",
    "slice_examples": "Double stems, before and after",
    "slice_3d": "3D view of the corrected slice",
}


def _e(text: Any) -> str:
    return html.escape(str(text))


def _num(v: Any, scale: float = 1.0, fmt: str = ".3f", unit: str = "") -> str:
    if v is None:
        return "–"
    return f"{v * scale:{fmt}}{unit}"


def _row(label: str, before: Any, after: Any, scale: float, fmt: str, unit: str, lower_is_better: bool | None) -> str:
    """A before | after row; the after cell green when it improved, red when it got worse (biases by size)."""
    cls = ""
    if lower_is_better is not None and before is not None and after is not None and abs(after) != abs(before):
        cls = "better" if (abs(after) < abs(before)) == lower_is_better else "worse"
    return (
        f"<tr><td class='l'>{_e(label)}</td><td>{_num(before, scale, fmt, unit)}</td>"
        f"<td class='{cls}'>{_num(after, scale, fmt, unit)}</td></tr>"
    )


def _stem_rows(b: Mapping | None, a: Mapping) -> list[str]:
    def g(d, *keys):
        return None if d is None else _dig(d, keys)

    rows = [
        ("detected stems", "detected", 1, "d", "", None),
        ("matched stems", "matched_detected", 1, "d", "", None),
        ("completeness", "completeness", 100, ".1f", " %", False),
        ("correctness", "correctness", 100, ".1f", " %", False),
        ("commission", "commission", 100, ".1f", " %", True),
        ("position error, mean", ("position_m", "mean"), 100, ".1f", " cm", True),
        ("position error, RMSE", ("position_m", "rmse"), 100, ".1f", " cm", True),
        ("position bias dx (east)", ("position_m", "bias_dx"), 100, "+.1f", " cm", True),
        ("position bias dy (north)", ("position_m", "bias_dy"), 100, "+.1f", " cm", True),
        ("DBH RMSE", ("dbh", "rmse_m"), 100, ".2f", " cm", True),
        ("DBH bias", ("dbh", "bias_m"), 100, "+.2f", " cm", True),
        ("DBH RMSE (relative)", ("dbh", "rmse_pct"), 1, ".1f", " %", True),
        ("DBH bias (relative)", ("dbh", "bias_pct"), 1, "+.1f", " %", True),
    ]
    out = []
    for label, key, scale, fmt, unit, lower in rows:
        keys = key if isinstance(key, tuple) else (key,)
        out.append(_row(label, g(b, *keys), g(a, *keys), scale, fmt, unit, lower))
    return out


def _dig(d: Mapping | None, keys: tuple) -> Any:
    for k in keys:
        if d is None:
            return None
        d = d.get(k)
    return d


#: What an undefined value of the DBH-class table means, by the number it stands for.
_UNDEFINED = {"completeness": "no reference stem", "correctness": "none detected"}
_NONE_MATCHED = "none matched"
_NO_STEM = "no stem of this class, in the reference or detected"


def _class_table(b: Mapping | None, a: Mapping) -> str:
    head = (
        "<tr><th class='l'>DBH class</th><th>reference</th><th>completeness<br>before → after</th>"
        "<th>correctness<br>before → after</th><th>position RMSE (cm)<br>before → after</th>"
        "<th>DBH RMSE (cm)<br>before → after</th><th>DBH bias (cm)<br>before → after</th></tr>"
    )
    rows = []
    before_classes = b["by_dbh_class"] if b is not None else [None] * len(a["by_dbh_class"])
    for cb, ca in zip(before_classes, a["by_dbh_class"]):
        start = f"<tr><td class='l'>{_e(ca['label'])}</td><td>{ca['reference']}</td>"
        if ca["reference"] == 0 and ca["detected"] == 0 and (cb is None or cb["detected"] == 0):
            rows.append(f"{start}<td colspan='5' class='muted'>{_NO_STEM}</td></tr>")
            continue
        cells = (
            _class_pair(cb, ca, ("completeness",), 100, ".0f", " %"),
            _class_pair(cb, ca, ("correctness",), 100, ".0f", " %"),
            _class_pair(cb, ca, ("position_m", "rmse"), 100, ".1f"),
            _class_pair(cb, ca, ("dbh", "rmse_m"), 100, ".2f"),
            _class_pair(cb, ca, ("dbh", "bias_m"), 100, "+.2f"),
        )
        rows.append(start + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    return f"<table>{head}{''.join(rows)}</table>"


def _class_pair(cb: Mapping | None, ca: Mapping, keys: tuple, scale: float, fmt: str, unit: str = "") -> str:
    """One class's "before → after", the unit with each number ("50 % → 100 %"). A value with nothing to
    measure says why ("50 % → none detected"), once when neither side has one; "–": no input stems."""
    why = _UNDEFINED.get(keys[0], _NONE_MATCHED)
    before, after = (None if cb is None else _dig(cb, keys)), _dig(ca, keys)
    if after is None and (before is None or cb is None):
        return why if cb is not None else f"– → {why}"
    b_text = "–" if cb is None else why if before is None else _num(before, scale, fmt, unit)
    return f"{b_text} → {why if after is None else _num(after, scale, fmt, unit)}"


def _trajectory_table(title: str, b: Mapping, a: Mapping) -> str:
    rows = []
    for quantity, unit, scale, fmt in (
        ("horizontal_m", "cm", 100, ".1f"),
        ("vertical_m", "cm", 100, ".1f"),
        ("heading_deg", "deg", 1, ".3f"),
    ):
        for stat in ("rmse", "p95", "max"):
            rows.append(
                _row(
                    f"{quantity.split('_')[0]} {stat.upper() if stat == 'rmse' else stat}",
                    b[quantity][stat],
                    a[quantity][stat],
                    scale,
                    fmt,
                    f" {unit}",
                    True,
                )
            )
    return (
        f"<h3>{_e(title)} ({a['poses']:,} poses)</h3><table><tr><th class='l'></th><th>before</th>"
        f"<th>after</th></tr>{''.join(rows)}</table>"
    )


def _control_section(control: Mapping) -> str:
    """Control stems: what became of each, and how far the corrected stems lie from them at 1.3 m."""
    residual = control.get("residual_at_1_3m_after", {}).get("by_stem", {})
    rows = "".join(
        f"<tr><td class='l'>{_e(i)}</td><td class='l'>{_e(status)}</td>"
        f"<td>{_num(residual.get(i), 100, '.1f', ' cm')}</td></tr>"
        for i, status in (control.get("status") or {}).items()
    )
    return (
        f"<h2>Control stems</h2><p>{_e(control.get('summary', ''))}. Control stems tied in the correction "
        f"were fitted to; the others are an independent check (file <code>{_e(control.get('file', ''))}"
        f"</code>).</p><table><tr><th class='l'>control stem</th><th class='l'>in the correction</th>"
        f"<th>distance to the corrected stem at 1.3 m</th></tr>{rows}</table>"
    )


def render_html(report: Mapping, figures: Mapping[str, bytes]) -> str:
    """The report page from report.json (with its ``accuracy`` section) and the figures' PNG bytes."""
    acc = report["accuracy"]
    parts = _head(report.get("inputs", {}).get("survey", ""), acc["inputs"])
    if acc["warnings"]:
        parts.append("<h2>Warnings</h2>" + "".join(f"<div class='warn'>{_e(w)}</div>" for w in acc["warnings"]))
    stems = acc.get("stems")
    if stems is not None:
        parts += _stems_section(stems, acc["parameters"])
    ds = acc.get("double_stems")
    if ds is not None:
        parts += _double_stems_section(ds)
    control = report.get("control")
    if control:
        parts.append(_control_section(control))
    parts += _trajectory_section(acc["trajectory"])
    parts += _figures_section(figures)
    parts += _settings_sections(acc["parameters"], report.get("config"), acc["software"])
    return "\n".join(parts)


def _head(survey: str, inputs: Mapping) -> list[str]:
    """The document's head and the line naming the inputs."""
    return [
        f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>forestslam accuracy report"
        f"</title><style>{CSS}</style></head><body>",
        "<h1>Accuracy report</h1>",
        f"<p class='muted'>Survey <code>{_e(survey)}</code>, trajectory <code>{_e(inputs['trajectory'])}"
        f"</code>; reference <code>{_e(inputs['reference'] or 'none')}</code>; truth trajectory "
        f"<code>{_e(inputs['truth_trajectory'] or 'none')}</code>.</p>",
    ]


def _stems_section(stems: Mapping, p: Mapping) -> list[str]:
    """Stems against the reference: the counts, the overall table and the table by DBH class."""
    r = stems["reference"]
    return [
        "<h2>Stems against the reference</h2>",
        f"<p>{r['total']} reference stems, {r['counted']} of them with DBH ≥ "
        f"{100 * p['detection_limit_m']:g} cm (the detection limit; only these count for completeness). "
        f"Detected stems are matched one-to-one to reference stems within {100 * p['gate_m']:g} cm "
        "(Hungarian assignment). Errors are detected − reference.</p>",
        "<table><tr><th class='l'></th><th>before correction</th><th>after correction</th></tr>"
        + "".join(_stem_rows(stems["before"], stems["after"]))
        + "</table>",
        "<h3>By DBH class (reference DBH; correctness by detected DBH)</h3>",
        _class_table(stems["before"], stems["after"]),
    ]


def _double_stems_section(ds: Mapping) -> list[str]:
    """How far apart one stem's passes lie, before and after."""
    return [
        "<h2>Double stems</h2>",
        f"<p>{ds['stems']} stems of the corrected cloud were seen on two or more passes in the "
        f"breast-height slice. Largest distance between the circle centres of one stem's passes: median "
        f"{_num(ds['before']['median'], 100, '.1f', ' cm')} before, "
        f"{_num(ds['after']['median'], 100, '.1f', ' cm')} after the correction "
        f"(95th percentile {_num(ds['before']['p95'], 100, '.1f', ' cm')} → "
        f"{_num(ds['after']['p95'], 100, '.1f', ' cm')}).</p>",
    ]


def _trajectory_section(traj: Mapping) -> list[str]:
    """The correction's size and, with a truth, the errors over the whole trajectory and in the stand."""
    c = traj["correction"]
    parts = [
        "<h2>Trajectory</h2>",
        "<h3>Correction (corrected − input)</h3><table><tr><th class='l'></th><th>mean</th><th>p95</th>"
        "<th>max</th></tr>"
        + "".join(
            f"<tr><td class='l'>{label}</td>"
            + "".join(f"<td>{_num(c[key][s], scale, fmt, unit)}</td>" for s in ("mean", "p95", "max"))
            + "</tr>"
            for label, key, scale, fmt, unit in (
                ("horizontal", "horizontal_m", 100, ".1f", " cm"),
                ("vertical", "vertical_m", 100, ".1f", " cm"),
                ("heading", "heading_deg", 1, ".3f", " deg"),
            )
        )
        + "</table>",
    ]
    if "error" in traj:
        e = traj["error"]
        parts.append(
            _trajectory_table("Error against the truth, whole trajectory", e["all"]["before"], e["all"]["after"])
        )
        parts.append(
            _trajectory_table("Error against the truth, in the stand", e["in_stand"]["before"], e["in_stand"]["after"])
        )
        parts.append(f"<p class='muted'>In the stand: {_e(e['in_stand']['definition'])}.</p>")
    return parts


def _figures_section(figures: Mapping[str, bytes]) -> list[str]:
    """Every figure drawn, in the page's order, as an inline PNG with its title and caption."""
    parts = ["<h2>Figures</h2>"]
    for name in ("stem_map", "error_histograms", "slice_examples", "slice_3d", "correction", "trajectory_error"):
        png = figures.get(name)
        if png is None:
            continue
        data = base64.b64encode(png).decode("ascii")
        parts.append(
            f"<figure id='{name}'><h3>{_e(TITLES[name])}</h3><img alt='{_e(TITLES[name])}' "
            f"src='data:image/png;base64,{data}'><figcaption>{_e(CAPTIONS[name])}</figcaption></figure>"
        )
    return parts


def _settings_sections(parameters: Mapping, correction_config: Mapping | None, software: Mapping) -> list[str]:
    """The report's parameters, the correction's configuration, the software, and the page's end."""
    parts = [
        "<h2>Parameters</h2><table>"
        + "".join(f"<tr><td class='l'>{_e(k)}</td><td class='l'>{_e(v)}</td></tr>" for k, v in parameters.items())
        + "</table>"
    ]
    if correction_config is not None:
        parts.append(
            "<details><summary>Configuration of the correction</summary><pre>"
            + _e(json.dumps(correction_config, indent=1))
            + "</pre></details>"
        )
    parts.append(
        "<h2>Software</h2><table>"
        + "".join(f"<tr><td class='l'>{_e(k)}</td><td class='l'>{_e(v)}</td></tr>" for k, v in software.items())
        + "</table>"
    )
    parts.append(
        "<p class='muted'>Written by forestslam; the numbers of every table and figure are in "
        "report.json under <code>accuracy</code>.</p></body></html>"
    )
    return parts
