"""Progress of long stages on the command line: a bar per stage on a terminal, a plain line every few
seconds elsewhere (a log file, a job scheduler's output, a pipe), so neither stays silent."""

from __future__ import annotations

import shutil
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable, TextIO

PLAIN_EVERY_S = 5.0  # without a terminal, one progress line per stage at most this often


@dataclass(frozen=True)
class Stage:
    """How a stage is shown: its label and what it counts."""

    label: str
    unit: str = "points"


def _on_a_terminal(stream: TextIO) -> bool:
    """A terminal that knows its width: there a bar redraws in place; anywhere else it is noise."""
    if not (hasattr(stream, "isatty") and stream.isatty()):
        return False
    return shutil.get_terminal_size(fallback=(0, 0)).columns > 0


def _amount(value: float, unit: str) -> str:
    if unit == "points" and value >= 1e6:
        return f"{value / 1e6:.1f} M"
    return f"{value:,.0f}"


class StagedProgress:
    """One progress display per pipeline stage, fed by the API's ``progress(stage, done, total)``.

    On a terminal each stage gets a tqdm bar; elsewhere a line ``label: 45 % (1.2 M of 2.6 M points),
    12 s`` is written at most every :data:`PLAIN_EVERY_S` seconds and when the stage completes.
    """

    def __init__(
        self, stages: dict[str, Stage], stream: TextIO | None = None, clock: Callable[[], float] = time.monotonic
    ):
        self.stages, self.stream, self.clock = stages, stream or sys.stderr, clock
        self.bars: dict[str, Any] = {}
        self.plain = not _on_a_terminal(self.stream)
        self.started: dict[str, float] = {}
        self.last_line: dict[str, float] = {}

    def _stage(self, name: str) -> Stage:
        return self.stages.get(name, Stage(name))

    def __call__(self, stage: str, done: float, total: float) -> None:
        if self.plain:
            self._line(stage, done, total)
            return
        if stage not in self.bars:
            self.close()
            self.bars[stage] = _progress_bar(self._stage(stage), total, self.stream)
        self.bars[stage].update(done - self.bars[stage].n)

    def _line(self, stage: str, done: float, total: float) -> None:
        now = self.clock()
        start = self.started.setdefault(stage, now)
        complete = total > 0 and done >= total
        if not complete and now - self.last_line.get(stage, start) < PLAIN_EVERY_S:
            return
        self.last_line[stage] = now
        s = self._stage(stage)
        share = f"{100 * done / total:.0f} % " if total > 0 else ""
        print(
            f"{s.label}: {share}({_amount(done, s.unit)} of {_amount(total, s.unit)} {s.unit}), {now - start:.0f} s",
            file=self.stream,
            flush=True,
        )

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()
        self.bars = {}


def _progress_bar(stage: Stage, total: float, stream: TextIO):
    from tqdm import tqdm

    return tqdm(
        total=round(total, 1),
        desc=stage.label,
        unit=stage.unit,
        file=stream,
        leave=False,
        bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} {unit} [{elapsed}<{remaining}]",
    )
