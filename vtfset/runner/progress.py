"""Progress of the stages that run together: one rich progress bar per stage on a terminal (in one
live display, since stages overlap), plain log lines otherwise (CI, logs)."""

from __future__ import annotations

import sys
import time

from .execute import Outcome


class _Stage:
    def __init__(self, total: int, skipped: int) -> None:
        self.total, self.skipped = total, skipped
        self.done = self.failed = 0
        self.t0 = self.last = time.time()
        self.task = None  # its row in the live display, once it has work


class RunProgress:
    """`stages`: name -> (items to run now, items up to date). A stage's total grows as streamed
    items join it (`grow`)."""

    PLAIN_EVERY_S = 5.0

    def __init__(self, stages: dict[str, tuple[int, int]], stream=None) -> None:
        self.stream = stream or sys.stderr
        self.stages = {name: _Stage(total, skipped) for name, (total, skipped) in stages.items()}
        self._bar: Progress | None = None
        if self.stream.isatty():
            from rich.console import Console  # only on a terminal: 0.1 s of start-up otherwise spent for nothing
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                                       TimeRemainingColumn)

            self._bar = Progress(TextColumn("[bold]{task.description:<8}"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("{task.fields[failed]} failed"), TimeElapsedColumn(),
                                 TextColumn("eta"), TimeRemainingColumn(), console=Console(file=self.stream))
            self._bar.start()
        for name, s in self.stages.items():
            if s.total:
                self._begin(name, s)

    def _begin(self, name: str, s: _Stage) -> None:
        if self._bar is not None:
            s.task = self._bar.add_task(name, total=s.total, failed=0)
        else:
            self._line(name, f"{s.total} to run, {s.skipped} up to date")

    def _line(self, name: str, text: str) -> None:
        print(f"[{name}] {text}", file=self.stream, flush=True)

    def grow(self, name: str) -> None:
        """One more item of `name` to run (its inputs just finished)."""
        s = self.stages[name]
        s.total += 1
        if s.task is not None:
            self._bar.update(s.task, total=s.total)
        elif self._bar is not None:
            self._begin(name, s)

    def update(self, outcome: Outcome) -> None:
        name, s = outcome.stage, self.stages[outcome.stage]
        if outcome.ok:
            s.done += 1
        else:
            s.failed += 1
        finished = s.done + s.failed
        failure = f"FAILED {outcome.item}: {outcome.reason}: {outcome.message}"
        if self._bar is not None:
            if not outcome.ok:
                self._bar.console.print(f"[{name}] {failure}", markup=False, highlight=False)
            self._bar.update(s.task, completed=finished, failed=s.failed)
            return
        now = time.time()
        if not outcome.ok:
            self._line(name, failure)
        if now - s.last >= self.PLAIN_EVERY_S or finished == s.total:
            rate = finished / max(now - s.t0, 1e-9)
            eta = (s.total - finished) / rate if rate else 0.0
            self._line(name, f"{finished}/{s.total} ({s.failed} failed), {rate:.2f} items/s, eta {eta:.0f}s")
            s.last = now

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
