"""Each stage's figures for the run that last ran its items, kept by the runner in the workspace
(`W/<stage>/_stats.json`), read by `vtfset status --json` and the benches.

A stage's own speed is its frames over the seconds it was busy, not over the run's wall time:
stages stream into each other, so every stage of a run spans nearly the whole run, and frames over
that span would give every stage about the same (wrong) rate.

    run_wall_s           the whole run's wall time, for comparison
    wall_s               from the stage's first item's start to its last item's end
    busy_s               seconds with at least one of the stage's items running (the union of their spans)
    item_seconds         the items' seconds added up: worker-seconds the stage took
    workers_mean         item_seconds / busy_s: how many of its items ran at once, on average
    items, failed        items that ran (failed among them); items_per_s = items / busy_s
    frames               the sum of the items' `frames` results (stages that report frames)
    frames_per_s         frames / busy_s: the stage's rate while it ran, with the workers it had
    frames_per_worker_s  frames / item_seconds: one worker's rate (items sharing the cores with
                         other stages' items run slower than alone; bench pipeline times parts alone)
    busy_share           busy_s / run_wall_s (for the encoder: how well the stages before it keep it
                         fed; 1.0 = never idle)
    item_s               the median and the largest item's seconds
"""

from __future__ import annotations

import dataclasses
import statistics

from ..config import ConfigError, build
from ..settings import section
from ..workspace import STATS, Workspace
from .execute import Outcome


@section
class ItemSeconds:
    median: float
    max: float


@section
class RunStats:
    """A stage's `_stats.json`: what the runner writes, and all that a reader accepts back (a file
    edited or replaced by anything else counts as not recorded)."""

    run: str
    run_wall_s: float
    wall_s: float
    busy_s: float
    item_seconds: float
    workers_mean: float | None
    items: int
    failed: int
    items_per_s: float | None
    frames: int | None
    frames_per_s: float | None
    frames_per_worker_s: float | None
    busy_share: float | None
    item_s: ItemSeconds


STATS_LIMIT = 2 ** 16  # bytes: the runner's figures are a few hundred


def _union_seconds(spans: list[tuple[float, float]]) -> float:
    busy, reach = 0.0, float("-inf")
    for a, b in sorted(spans):
        if b > reach:
            busy += b - max(a, reach)
            reach = b
    return busy


def _rate(count: float, seconds: float, digits: int) -> float | None:
    return round(count / seconds, digits) if seconds > 0 else None


def stage_stats(run: str, outcomes: list[Outcome], run_started: float, run_ended: float) -> dict:
    spans = [(o.started, o.started + o.seconds) for o in outcomes]
    wall = max(b for _, b in spans) - min(a for a, _ in spans)
    busy = _union_seconds(spans)
    seconds = [o.seconds for o in outcomes]
    worker_seconds = sum(seconds)
    frames = [o.frames for o in outcomes if o.ok and o.frames is not None]
    run_wall = run_ended - run_started
    return dataclasses.asdict(RunStats(
        run=run, run_wall_s=round(run_wall, 3), wall_s=round(wall, 3), busy_s=round(busy, 3),
        item_seconds=round(worker_seconds, 3), workers_mean=_rate(worker_seconds, busy, 2),
        items=len(outcomes), failed=sum(not o.ok for o in outcomes),
        items_per_s=_rate(len(outcomes), busy, 3),
        frames=sum(frames) if frames else None,
        frames_per_s=_rate(sum(frames), busy, 2) if frames else None,
        frames_per_worker_s=_rate(sum(frames), worker_seconds, 2) if frames else None,
        busy_share=_rate(busy, run_wall, 3),
        item_s=ItemSeconds(median=round(statistics.median(seconds), 4), max=round(max(seconds), 4))))


def save_run_stats(ws: Workspace, run: str, outcomes: dict[str, list[Outcome]], run_started: float,
                   run_ended: float) -> None:
    """Keep the figures of every stage that ran items in this run; the others keep their last."""
    for stage, done in outcomes.items():
        if done:
            ws.save_stage_file(stage, STATS, stage_stats(run, done, run_started, run_ended))


def last_run_stats(ws: Workspace, stage: str) -> dict | None:
    """The stage's last figures as the runner wrote them, or None (absent, damaged or tampered)."""
    stored = ws.load_stage_file(stage, STATS, limit=STATS_LIMIT)
    try:
        return dataclasses.asdict(build(RunStats, stored, f"{STATS}: ")) if stored is not None else None
    except ConfigError:
        return None
