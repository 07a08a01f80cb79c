"""Campaigns on Dask: a broken survey fails alone, rows are right, and results equal serial runs."""

from __future__ import annotations

import csv
import dataclasses
import json
import shutil
from pathlib import Path

import pytest

from forestslam.batch import (
    COMPLETE_MARKER,
    STATUS_FAILED,
    STATUS_NOTHING,
    STATUS_OK,
    BatchJob,
    BatchRow,
    BatchSummary,
    ClusterError,
    read_manifest,
    run_batch,
    run_job,
    trajectory_digest,
)
from forestslam.config import Config
from forestslam.errors import InputFormatError, NothingToCorrectError, OutputError, TimeBaseError
from forestslam.outputs import OUTPUT_FILES
from forestslam.pipeline import correct


def make_campaign(root: Path, saved_survey) -> Path:
    """Two tiny surveys, a truncated LAZ and a job with a broken config, listed in a CSV manifest."""
    for seed in (1, 2):
        shutil.copytree(saved_survey("batch", seed), root / f"s{seed}")
    (root / "broken").mkdir()
    laz = (root / "s1" / "survey.laz").read_bytes()
    (root / "broken" / "survey.laz").write_bytes(laz[: len(laz) * 6 // 10])
    shutil.copy(root / "s1" / "trajectory.csv", root / "broken" / "trajectory.csv")
    (root / "bad.toml").write_text("[stems]\nno_such_key = 1\n")
    (root / "manifest.csv").write_text(
        "name,survey,trajectory,config\n"
        "s1,s1/survey.laz,s1/trajectory.csv,\n"
        "broken,broken/survey.laz,broken/trajectory.csv,\n"
        "s2,s2/survey.laz,s2/trajectory.csv,\n"
        "badcfg,s2/survey.laz,s2/trajectory.csv,bad.toml\n"
    )
    return root / "manifest.csv"


# One test for the whole campaign: under pytest-xdist a shared fixture would run once per worker process.
@pytest.mark.slow
def test_campaign_on_a_local_cluster(tmp_path, saved_survey):
    manifest = make_campaign(tmp_path, saved_survey)
    calls = []
    summary = run_batch(
        read_manifest(manifest),
        tmp_path / "out",
        Config(),
        progress=lambda row, done, total: calls.append((row.name, done, total)),
    )
    serial_out = tmp_path / "serial_s1"
    serial_out.mkdir()
    serial = correct(tmp_path / "s1" / "survey.laz", tmp_path / "s1" / "trajectory.csv", serial_out, Config())

    # 1. A failing job does not stop the others; each failure keeps its kind and a one-line message.
    assert [(r.name, r.status, r.exit_code) for r in summary.rows] == [  # manifest order
        ("s1", STATUS_OK, 0),
        ("broken", STATUS_FAILED, 2),
        ("s2", STATUS_OK, 0),
        ("badcfg", STATUS_FAILED, 2),
    ]
    broken = summary.rows[1]
    assert "broken/survey.laz is truncated" in broken.error and "\n" not in broken.error
    assert "no_such_key" in summary.rows[3].error
    for name in ("s1", "s2"):
        assert sorted(p.name for p in (tmp_path / "out" / name).iterdir()) == sorted([*OUTPUT_FILES, COMPLETE_MARKER])
    assert not (tmp_path / "out" / "broken").exists()  # a failed survey leaves no folder
    assert summary.exit_code == 4
    assert [done for _, done, _ in calls] == [1, 2, 3, 4] and {total for _, _, total in calls} == {4}
    assert sorted(name for name, _, _ in calls) == ["badcfg", "broken", "s1", "s2"]

    # 2. The rows say what the correction's report says.
    row, rep = summary.rows[0], serial.report()
    assoc = rep["rounds"][-1]["association"]
    assert (row.stems, row.landmarks, row.observations_used) == (len(serial.stems), assoc["landmarks"], assoc["used"])
    assert row.stems > 0 and row.landmarks > 0
    assert row.correction_mean_m == rep["correction"]["horizontal_m"]["mean"]
    assert row.correction_max_m == rep["correction"]["horizontal_m"]["max"]
    assert row.time_s > 0 and row.out_dir == str((tmp_path / "out" / "s1").resolve())
    with open(tmp_path / "out" / "batch_summary.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert [(t["name"], t["status"], t["stems"]) for t in table] == [
        (r.name, r.status, "" if r.stems is None else str(r.stems)) for r in summary.rows
    ]
    saved = json.loads((tmp_path / "out" / "batch_summary.json").read_text())
    assert saved["counts"] == {"ok": 2, "failed": 2, "nothing-to-correct": 0, "interrupted": 0}
    assert saved["jobs"][0]["trajectory_sha256"] == row.trajectory_sha256
    lines = summary.to_text().splitlines()
    assert len(lines) == 6 and lines[-1].startswith("4 surveys: 2 ok, 2 failed")
    col = lines[0].index("status")
    assert all(line[col - 2 : col] == "  " and line[col] != " " for line in lines[1:5])

    # 3. On the cluster as in serial: the same corrected trajectory, to the last bit, and the same files.
    assert row.trajectory_sha256 == trajectory_digest(serial.corrected_trajectory)
    for name in ("trajectory_corrected.csv", "stems.csv"):
        assert (tmp_path / "out" / "s1" / name).read_bytes() == (serial_out / name).read_bytes()

    # 4. A second batch into the same folder is refused before any cluster starts.
    with pytest.raises(OutputError, match=r"already holds results \(batch_summary.csv, .*s1/"):
        run_batch(read_manifest(manifest), tmp_path / "out")

    # 5. --resume skips what finished (its row reported again, its folder untouched) and runs the rest.
    stamp = (tmp_path / "out" / "s1" / "corrected.laz").stat().st_mtime_ns
    again = run_batch(read_manifest(manifest), tmp_path / "out", Config(), resume=True)
    assert again.rows[0] == summary.rows[0] and again.rows[2] == summary.rows[2]
    assert (tmp_path / "out" / "s1" / "corrected.laz").stat().st_mtime_ns == stamp
    assert [r.status for r in again.rows] == [STATUS_OK, STATUS_FAILED, STATUS_OK, STATUS_FAILED]

    # 6. Interrupted after its first survey: that one is whole, the rest "interrupted", the summary written;
    #    --resume then corrects only the rest.
    def stop_after_first(row, done, total):
        if row.status == STATUS_OK:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_batch(read_manifest(manifest), tmp_path / "out2", Config(), progress=stop_after_first)
    stopped = json.loads((tmp_path / "out2" / "batch_summary.json").read_text())
    statuses = {j["name"]: j["status"] for j in stopped["jobs"]}
    assert stopped["counts"]["ok"] >= 1  # a job may also end while the cluster closes: it is reported ok
    for name, status in statuses.items():
        if status == STATUS_OK:
            assert sorted(p.name for p in (tmp_path / "out2" / name).iterdir()) == sorted(
                [*OUTPUT_FILES, COMPLETE_MARKER]
            )
        else:
            assert not (tmp_path / "out2" / name).exists(), name
    # A survey still running when the cluster closed may leave its hidden staging folder (its worker was
    # stopped): the resumed run removes it (its process is gone) and finishes the survey.
    resumed = run_batch(read_manifest(manifest), tmp_path / "out2", Config(), resume=True)
    assert [r.status for r in resumed.rows] == [STATUS_OK, STATUS_FAILED, STATUS_OK, STATUS_FAILED]
    assert not [p for p in (tmp_path / "out2").iterdir() if p.name.startswith(".")]  # no staging left


def test_job_errors_become_rows(tmp_path, monkeypatch):
    job = BatchJob("j", tmp_path / "a.laz", tmp_path / "t.csv")
    cases = [
        (NothingToCorrectError("no stem was seen\ntwice"), STATUS_NOTHING, 3, "no stem was seen twice"),
        (TimeBaseError("times do not overlap"), STATUS_FAILED, 2, "times do not overlap"),
        (ValueError("a bug"), STATUS_FAILED, 1, "ValueError: a bug"),
    ]
    for exc, status, code, message in cases:

        def fake(*args, exc=exc, **kwargs):
            raise exc

        monkeypatch.setattr("forestslam.pipeline.correct", fake)
        row = run_job(job, str(tmp_path / "out"), Config())
        assert (row.status, row.exit_code, row.error) == (status, code, message)
        assert row.time_s >= 0 and not (tmp_path / "out" / "j").exists()  # a failed job leaves no folder


def test_overwrite_replaces_an_earlier_run_as_a_whole_and_a_failed_job_leaves_it_as_it_was(tmp_path, monkeypatch):
    sub = tmp_path / "out" / "j"
    touch(*(sub / name for name in OUTPUT_FILES), sub / "notes.txt")
    job = BatchJob("j", tmp_path / "a.laz", tmp_path / "t.csv")

    def fail(*args, **kwargs):
        raise NothingToCorrectError("no stems")

    monkeypatch.setattr("forestslam.pipeline.correct", fail)
    run_job(job, str(tmp_path / "out"), Config(), overwrite=True)
    assert sorted(p.name for p in sub.iterdir()) == sorted([*OUTPUT_FILES, "notes.txt"])

    def succeed(survey, trajectory, out_dir, *args, **kwargs):
        (Path(out_dir) / "report.json").write_text("{}")
        raise KeyboardInterrupt  # interrupted after a first file: the earlier run stays whole

    monkeypatch.setattr("forestslam.pipeline.correct", succeed)
    with pytest.raises(KeyboardInterrupt):
        run_job(job, str(tmp_path / "out"), Config(), overwrite=True)
    assert sorted(p.name for p in sub.iterdir()) == sorted([*OUTPUT_FILES, "notes.txt"])
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["j"]  # no staging folder left


def test_output_folders_are_checked_before_the_cluster_starts(tmp_path):
    touch(
        tmp_path / "out/a/survey.laz",
        tmp_path / "out/a/trajectory.csv",
        tmp_path / "b/survey.laz",
        tmp_path / "b/trajectory.csv",
        tmp_path / "out/b/old.txt",
    )
    inside = BatchJob("a", tmp_path / "out/a/survey.laz", tmp_path / "out/a/trajectory.csv")
    busy = BatchJob("b", tmp_path / "b/survey.laz", tmp_path / "b/trajectory.csv")
    with pytest.raises(OutputError, match=r"out/a holds the input survey.laz of job 'a'"):
        run_batch([inside], tmp_path / "out", overwrite=True)
    with pytest.raises(OutputError, match=r"already holds results \(b/\); pass --resume"):
        run_batch([busy], tmp_path / "out")
    with pytest.raises(InputFormatError, match=r"job 2 \(B\): name 'B' repeats job 1 \(b\)"):
        run_batch([busy, dataclasses.replace(busy, name="B")], tmp_path / "out2")
    with pytest.raises(ClusterError, match="cannot reach the Dask scheduler at http://nowhere"):
        run_batch([dataclasses.replace(busy, name="c")], tmp_path / "out3", scheduler="http://nowhere")
    assert not (tmp_path / "out3").exists()


def test_summary_table_is_aligned():
    rows = (
        BatchRow("plot-001", STATUS_OK, 0, 12.34, 31, 12, 40, 0.1234, 0.5),
        BatchRow("b", STATUS_FAILED, 2, None, error="survey.laz is truncated"),
    )
    summary = BatchSummary(rows, 20.0, "local cluster", "/out")
    lines = summary.to_text().splitlines()
    assert lines[1].split() == ["plot-001", "ok", "31", "12", "40", "0.123", "0.500", "12.3"]
    assert lines[2].split()[:9] == ["b", "failed", "(2)", "-", "-", "-", "-", "-", "-"]
    assert lines[2].endswith("survey.laz is truncated")
    assert lines[0].index("time s") + len("time s") == lines[1].index("12.3") + len("12.3")
    assert summary.exit_code == 4 and summary.to_dict()["counts"] == {
        "ok": 1,
        "failed": 1,
        "nothing-to-correct": 0,
        "interrupted": 0,
    }


# Manifests: checked up front, every message naming its row.


def touch(*paths: Path) -> None:
    for p in paths:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("x")


def test_csv_manifest_paths_are_relative_to_its_folder(tmp_path, monkeypatch):
    touch(tmp_path / "c/a/survey.laz", tmp_path / "c/a/traj.csv", tmp_path / "c/ref.csv", tmp_path / "c/a/ctl.csv")
    (tmp_path / "c/m.csv").write_text(
        "# campaign 2024\nname,trajectory,survey,reference,control\n\n"
        "plot-a,a/traj.csv,a/survey.laz,ref.csv,a/ctl.csv\n"
    )
    monkeypatch.chdir(tmp_path)
    (job,) = read_manifest("c/m.csv")
    assert job == BatchJob(
        "plot-a",
        (tmp_path / "c/a/survey.laz").resolve(),
        (tmp_path / "c/a/traj.csv").resolve(),
        None,
        (tmp_path / "c/ref.csv").resolve(),
        (tmp_path / "c/a/ctl.csv").resolve(),
    )


@pytest.mark.parametrize(
    "rows, message",
    [
        ("a,a.laz,t.csv\nb,a.laz,missing.csv\n", r"m.csv line 3 \(b\): trajectory .*missing.csv not found"),
        ("a,a.laz,t.csv\nA,a.laz,t.csv\n", r"m.csv line 3 \(A\): name 'A' repeats m.csv line 2 \(a\)"),
        ("../up,a.laz,t.csv\n", r"m.csv line 2 \(../up\): name '../up' cannot be an output folder"),
        ("a b,a.laz,t.csv\n", r"name 'a b' cannot be an output folder"),
        ("a,t.csv,t.csv\n", r"m.csv line 2 \(a\): survey t.csv is not a .las or .laz file"),
        ("a,,t.csv\n", r"m.csv line 2 \(a\): empty survey field"),
        ("a,a.laz\n", r"m.csv line 2: 2 fields, the header has 3"),
    ],
)
def test_csv_manifest_errors_name_the_row(tmp_path, rows, message):
    touch(tmp_path / "a.laz", tmp_path / "t.csv")
    (tmp_path / "m.csv").write_text("name,survey,trajectory\n" + rows)
    with pytest.raises(InputFormatError, match=message):
        read_manifest(tmp_path / "m.csv")


def test_csv_manifest_header_is_checked(tmp_path):
    (tmp_path / "m.csv").write_text("name,cloud,trajectory\n")
    with pytest.raises(InputFormatError, match=r"line 1: .*\(unknown: cloud\) \(missing: survey\)"):
        read_manifest(tmp_path / "m.csv")
    with pytest.raises(InputFormatError, match="not found"):
        read_manifest(tmp_path / "nothing.csv")


def test_folder_manifest_rule(tmp_path):
    # A simulated survey's folder: trajectory.csv wins over the other tables.
    touch(
        *(
            tmp_path / "p1" / n
            for n in ("survey.laz", "trajectory.csv", "truth_trajectory.csv", "reference_stems.csv", "scene.json")
        )
    )
    # Any one other CSV/TXT is the trajectory; a config.toml is the job's config.
    touch(
        *(
            tmp_path / "p2" / n
            for n in ("cloud.LAS", "sbet.txt", "reference_stems.csv", "control_stems.csv", "config.toml")
        )
    )
    touch(tmp_path / ".hidden" / "x.laz", tmp_path / "README.md")
    j1, j2 = read_manifest(tmp_path)
    assert (j1.name, j1.trajectory.name, j1.reference.name, j1.config_path) == (
        "p1",
        "trajectory.csv",
        "reference_stems.csv",
        None,
    )
    assert (j2.name, j2.survey.name, j2.trajectory.name, j2.config_path.name, j2.control.name) == (
        "p2",
        "cloud.LAS",
        "sbet.txt",
        "config.toml",
        "control_stems.csv",
    )
    assert j1.control is None


def test_folder_manifest_ambiguity_is_an_error(tmp_path):
    touch(
        tmp_path / "p1/survey.laz",
        tmp_path / "p1/nav_a.csv",
        tmp_path / "p1/nav_b.csv",
        tmp_path / "p2/a.laz",
        tmp_path / "p2/b.laz",
        tmp_path / "p2/trajectory.csv",
    )
    with pytest.raises(InputFormatError) as err:
        read_manifest(tmp_path)
    text = str(err.value)
    assert "subfolder p1/: cannot tell the trajectory (nav_a.csv, nav_b.csv)" in text
    assert "subfolder p2/: holds 2 *.las/*.laz files (a.laz, b.laz)" in text
