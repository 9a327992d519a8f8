"""Progress of the stages that run together: one rich progress bar per stage on a terminal (in one
live display, since stages overlap), plain log lines otherwise (CI, logs); and one overall line for
the whole segment, with an ETA.

The overall ETA is the work left over the workers. Work left is, per stage, the items still to
run times that stage's mean seconds per item so far. A stage whose items stream in from the stage
before it (per-clip stages fed by per-video ones) does not know its count yet, so it is estimated
from what came in: as many of its items per finished upstream item as arrived so far, for every
upstream item still to finish. Until every stage with work left has finished one item, the ETA
is unknown and shown as "?".
"""

from __future__ import annotations

import sys
import time

from .execute import Outcome

OVERALL = "overall"


class _Stage:
    def __init__(self, total: int, skipped: int) -> None:
        self.total, self.skipped = total, skipped
        self.grown = 0  # of total: items that joined as their inputs finished
        self.done = self.failed = 0
        self.seconds = 0.0  # summed over finished items (each item's own run time)
        self.frames = 0
        self.framed = 0  # finished items that reported frames
        self.t0 = self.last = time.time()
        self.task = None  # its row in the live display, once it has work

    @property
    def finished(self) -> int:
        return self.done + self.failed


def _clock(seconds: float | None) -> str:
    if seconds is None:
        return "?"
    seconds = int(round(seconds))
    return f"{seconds // 3600}h{seconds // 60 % 60:02d}m" if seconds >= 3600 else (
        f"{seconds // 60}m{seconds % 60:02d}s" if seconds >= 60 else f"{seconds}s")


class RunProgress:
    """`stages`: name -> (items to run now, items up to date), in run order. A stage's total grows
    as streamed items join it (`grow`). `upstream`: name -> the stages of the segment whose items
    feed it (for the overall estimate); `workers`: how many items run at once."""

    PLAIN_EVERY_S = 5.0

    def __init__(self, stages: dict[str, tuple[int, int]], stream=None, upstream: dict[str, list[str]] | None = None,
                 workers: int = 1) -> None:
        self.stream = stream or sys.stderr
        self.stages = {name: _Stage(total, skipped) for name, (total, skipped) in stages.items()}
        self.upstream = {name: [u for u in (upstream or {}).get(name, []) if u in self.stages] for name in self.stages}
        self.workers = max(1, workers)
        self.t0 = self.last_overall = time.time()
        self._overall_task = None
        self._bar: Progress | None = None
        if self.stream.isatty():
            from rich.console import Console  # only on a terminal: 0.1 s of start-up otherwise spent for nothing
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._bar = Progress(TextColumn("[bold]{task.description:<8}"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("{task.fields[failed]} failed"), TimeElapsedColumn(),
                                 TextColumn("eta {task.fields[eta]}  {task.fields[note]}"),
                                 console=Console(file=self.stream))
            self._bar.start()
        for name, s in self.stages.items():
            if s.total:
                self._begin(name, s)
        if self._bar is not None and len(self.stages) > 1 and any(s.total for s in self.stages.values()):
            self._overall_task = self._bar.add_task(OVERALL, total=1, failed=0, eta="?", note="")
            self._show_overall()

    # -- the overall estimate --------------------------------------------------------------------

    def estimated_total(self, name: str, _seen: frozenset = frozenset()) -> float:
        """Items `name` will have run when the segment ends: its count now, plus, while an
        upstream stage still has items to finish, as many per upstream item as came so far."""
        s = self.stages[name]
        best = float(s.total)
        for up in self.upstream[name]:
            if up in _seen:
                continue
            u = self.stages[up]
            left = self.estimated_total(up, _seen | {name}) - u.finished
            if left > 0:
                per_item = s.grown / u.done if u.done else 1.0
                best = max(best, s.total + left * per_item)
        return best

    def overall(self) -> dict:
        """Items and frames done and (estimated) planned, and the ETA in seconds (None: unknown)."""
        done = planned = frames = frames_planned = 0.0
        work_left, known = 0.0, True
        for name, s in self.stages.items():
            total = self.estimated_total(name)
            done, planned = done + s.finished, planned + total
            left = total - s.finished
            if s.framed:
                frames += s.frames
                frames_planned += s.frames + left * s.frames / s.framed
            if left > 0:
                if s.finished:
                    work_left += left * s.seconds / s.finished
                else:
                    known = False
        return {"done": int(done), "planned": int(round(planned)), "frames": int(frames),
                "frames_planned": int(round(frames_planned)), "eta_s": work_left / self.workers if known else None,
                "elapsed_s": time.time() - self.t0}

    def overall_line(self) -> str:
        o = self.overall()
        frames = f", {o['frames']:,}/{o['frames_planned']:,} frames" if o["frames_planned"] else ""
        return (f"{o['done']}/{o['planned']} items{frames}, {_clock(o['elapsed_s'])} elapsed, "
                f"eta {_clock(o['eta_s'])}")

    def _show_overall(self) -> None:
        o = self.overall()
        frames = f"{o['frames']:,}/{o['frames_planned']:,} frames" if o["frames_planned"] else ""
        self._bar.update(self._overall_task, total=max(o["planned"], 1), completed=o["done"],
                         failed=sum(s.failed for s in self.stages.values()), eta=_clock(o["eta_s"]), note=frames)

    # -- events ----------------------------------------------------------------------------------

    def _begin(self, name: str, s: _Stage) -> None:
        if self._bar is not None:
            s.task = self._bar.add_task(name, total=s.total, failed=0, eta="?", note="")
        else:
            self._line(name, f"{s.total} to run, {s.skipped} up to date")

    def _line(self, name: str, text: str) -> None:
        print(f"[{name}] {text}", file=self.stream, flush=True)

    def grow(self, name: str) -> None:
        """One more item of `name` to run (its inputs just finished)."""
        s = self.stages[name]
        s.total += 1
        s.grown += 1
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
        s.seconds += outcome.seconds
        if outcome.frames is not None:
            s.frames += outcome.frames
            s.framed += 1
        finished = s.finished
        now = time.time()
        rate = finished / max(now - s.t0, 1e-9)
        eta = (s.total - finished) / rate if rate else 0.0
        failure = f"FAILED {outcome.item}: {outcome.reason}: {outcome.message}"
        if self._bar is not None:
            if not outcome.ok:
                self._bar.console.print(f"[{name}] {failure}", markup=False, highlight=False)
            self._bar.update(s.task, completed=finished, failed=s.failed, eta=_clock(eta))
            if self._overall_task is not None:
                self._show_overall()
            return
        if not outcome.ok:
            self._line(name, failure)
        if now - s.last >= self.PLAIN_EVERY_S or finished == s.total:
            self._line(name, f"{finished}/{s.total} ({s.failed} failed), {rate:.2f} items/s, eta {eta:.0f}s")
            s.last = now
        if len(self.stages) > 1 and (now - self.last_overall >= self.PLAIN_EVERY_S or self._all_finished()):
            self._line(OVERALL, self.overall_line())
            self.last_overall = now

    def _all_finished(self) -> bool:
        return all(s.finished == s.total for s in self.stages.values()) and all(
            self.estimated_total(name) <= s.total for name, s in self.stages.items())

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
