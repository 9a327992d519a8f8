"""Each stage's figures for the run that last ran its items, kept by the runner in the workspace
(`W/<stage>/_stats.json`), read by `vtfset status --json` and the benches:

    wall_s        from the stage's first item's start to its last item's end in that run (stages
                  that stream overlap, so these add up to more than the run's wall time)
    items, failed items that ran (failed among them)
    items_per_s   items / wall_s
    frames        the sum of the items' `frames` results (stages that report frames), and frames_per_s
    busy_share    the share of the run's wall time with at least one of the stage's items running
                  (for the encoder: how well the stages before it keep it fed; 1.0 = never idle)
    item_s        the median and the largest item's seconds
"""

from __future__ import annotations

import statistics

from ..workspace import STATS, Workspace
from .execute import Outcome


def _union_seconds(spans: list[tuple[float, float]]) -> float:
    busy, reach = 0.0, float("-inf")
    for a, b in sorted(spans):
        if b > reach:
            busy += b - max(a, reach)
            reach = b
    return busy


def stage_stats(run: str, outcomes: list[Outcome], run_started: float, run_ended: float) -> dict:
    spans = [(o.started, o.started + o.seconds) for o in outcomes]
    wall = max(b for _, b in spans) - min(a for a, _ in spans)
    frames = [o.frames for o in outcomes if o.ok and o.frames is not None]
    run_wall = run_ended - run_started
    seconds = [o.seconds for o in outcomes]
    return {
        "run": run, "items": len(outcomes), "failed": sum(not o.ok for o in outcomes), "wall_s": round(wall, 3),
        "items_per_s": round(len(outcomes) / wall, 3) if wall > 0 else None,
        "frames": sum(frames) if frames else None,
        "frames_per_s": round(sum(frames) / wall, 2) if frames and wall > 0 else None,
        "busy_share": round(_union_seconds(spans) / run_wall, 3) if run_wall > 0 else None,
        "item_s": {"median": round(statistics.median(seconds), 4), "max": round(max(seconds), 4)},
    }


def save_run_stats(ws: Workspace, run: str, outcomes: dict[str, list[Outcome]], run_started: float,
                   run_ended: float) -> None:
    """Keep the figures of every stage that ran items in this run; the others keep their last."""
    for stage, done in outcomes.items():
        if done:
            ws.save_stage_file(stage, STATS, stage_stats(run, done, run_started, run_ended))


def last_run_stats(ws: Workspace, stage: str) -> dict | None:
    return ws.load_stage_file(stage, STATS)
