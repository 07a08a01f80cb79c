"""What a campaign reports: one :class:`BatchRow` per survey, the :class:`BatchSummary` and its files."""

from __future__ import annotations

import csv
import dataclasses
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ..errors import BatchFailedError

STATUS_OK = "ok"
STATUS_FAILED = "failed"
STATUS_NOTHING = "nothing-to-correct"
STATUS_INTERRUPTED = "interrupted"  # the batch was stopped before this survey finished

#: What the CLI returns when every job ran but at least one failed (0: none failed).
EXIT_SOME_FAILED = BatchFailedError.exit_code  # one home: the error the CLI raises for it

SUMMARY_FILES = ("batch_summary.csv", "batch_summary.json")


@dataclass(frozen=True)
class BatchRow:
    """What one job reports back from its worker: a few numbers, never the point slices."""

    name: str
    status: str  # ok / failed / nothing-to-correct
    exit_code: int  # 0 ok; else the exit code of the error's kind (3: nothing to correct)
    time_s: float | None  # wall time of the job on its worker
    stems: int | None = None  # stems in the corrected cloud
    landmarks: int | None = None  # stems seen on 2+ passes, last round
    observations_used: int | None = None  # observations associated in the last round
    correction_mean_m: float | None = None  # horizontal correction of the trajectory, mean
    correction_max_m: float | None = None  # ... and max
    error: str = ""  # one-line message when not ok
    out_dir: str = ""
    trajectory_sha256: str = ""  # fingerprint of the corrected trajectory (time, xyz, quat float64)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


#: progress(row, done, total), called in the client as each job finishes.
BatchProgress = Callable[[BatchRow, int, int], None]

_TABLE_HEADER = ("name", "status", "stems", "landmarks", "obs used", "corr mean m", "corr max m", "time s", "error")
_NUMERIC_COLUMNS = range(2, 8)  # right-aligned in the table


@dataclass(frozen=True)
class BatchSummary:
    """The rows of a batch in manifest order, with the cluster they ran on."""

    rows: tuple[BatchRow, ...]
    wall_time_s: float
    scheduler: str  # "a local cluster (N workers x T threads)" or "ADDRESS (N workers)"
    out_dir: str

    def counts(self) -> dict[str, int]:
        return {
            s: sum(r.status == s for r in self.rows)
            for s in (STATUS_OK, STATUS_FAILED, STATUS_NOTHING, STATUS_INTERRUPTED)
        }

    @property
    def exit_code(self) -> int:
        """0 when no job failed (nothing-to-correct is an outcome, not a failure), else 4."""
        return EXIT_SOME_FAILED if self.counts()[STATUS_FAILED] else 0

    def to_dict(self) -> dict:
        return {
            "jobs": [r.to_dict() for r in self.rows],
            "counts": self.counts(),
            "wall_time_s": self.wall_time_s,
            "scheduler": self.scheduler,
            "out_dir": self.out_dir,
        }

    def to_text(self) -> str:
        """An aligned table, one line per survey, and a closing count."""
        lines = [_TABLE_HEADER, *(_table_cells(r) for r in self.rows)]
        widths = [max(len(line[i]) for line in lines) for i in range(len(_TABLE_HEADER) - 1)]
        text = []
        for line in lines:
            cells = [c.rjust(w) if i in _NUMERIC_COLUMNS else c.ljust(w) for i, (c, w) in enumerate(zip(line, widths))]
            text.append("  ".join(cells + [line[-1]]).rstrip())
        c = self.counts()
        stopped = f", {c[STATUS_INTERRUPTED]} interrupted" if c[STATUS_INTERRUPTED] else ""
        text.append(
            f"{plural(len(self.rows), 'survey')}: {c[STATUS_OK]} ok, {c[STATUS_FAILED]} failed, "
            f"{c[STATUS_NOTHING]} nothing to correct{stopped}; {self.wall_time_s:.1f} s on {self.scheduler}"
        )
        return "\n".join(text)


def _table_cells(r: BatchRow) -> tuple[str, ...]:
    """One survey's line of :meth:`BatchSummary.to_text`, cell by cell."""
    status = r.status if r.status == STATUS_OK else f"{r.status} ({r.exit_code})"
    return (
        r.name,
        status,
        cell(r.stems),
        cell(r.landmarks),
        cell(r.observations_used),
        cell(r.correction_mean_m, 3),
        cell(r.correction_max_m, 3),
        cell(r.time_s, 1),
        r.error,
    )


def cell(value: float | int | None, decimals: int = 0) -> str:
    """A number as the summary table shows it: '-' when absent."""
    if value is None:
        return "-"
    return f"{value:.{decimals}f}" if decimals else str(value)


def plural(n: int, word: str) -> str:
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def write_batch_summary(summary: BatchSummary, out_dir: str | Path) -> None:
    """Write ``batch_summary.csv`` (one row per job) and ``batch_summary.json``, each atomically."""
    from ..io.atomic import write_text
    from ..io.jsonio import write_json

    out = Path(out_dir)
    columns = [f.name for f in dataclasses.fields(BatchRow)]
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for r in summary.rows:
        writer.writerow(
            ["" if v is None else (f"{v:.6f}" if isinstance(v, float) else v) for v in (getattr(r, c) for c in columns)]
        )
    write_text(out / SUMMARY_FILES[0], buf.getvalue())
    write_json(out / SUMMARY_FILES[1], summary.to_dict())
