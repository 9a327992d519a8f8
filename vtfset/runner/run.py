"""Running a recipe over a workspace, and reporting where it stands.

Every stage's `prepare` runs first, before any item of any stage, so a missing or broken model pack
refuses the run in seconds rather than after hours of media work. Then the stages run in recipe
order. Consecutive per-video and per-clip stages stream on an executor that can (the local one):
as soon as an item is done, the items of later stages that read it are planned and handed to the
executor, so a clip is encoded while the next video is tracked and no core idles at a stage's
tail. A per-group stage (a subject, a split, the dataset) waits for its whole upstream stage, as
it must. Each stage is planned again at the end to count and settle what is done.
"""

from __future__ import annotations

import time
import uuid
from collections import Counter
from typing import Any

from ..manifest import Video
from ..workspace import Workspace
from .execute import Outcome, Task
from .executor import Executor
from .plan import (BLOCKED, DONE, FAILED, PENDING, PlannedItem, Planner, StagePlan, known_prepared, prepare,
                   store_prepared)
from .progress import RunProgress
from .stats import last_run_stats, save_run_stats
from .stage import EMPTY, ConfigView, Item, PerClip, PerVideo, Stage, StageRefused


class RunRefused(StageRefused):
    """One or more stages refused before anything ran; `summary` has the per-stage state."""

    def __init__(self, message: str, summary: dict):
        super().__init__(message)
        self.summary = summary


def stages_until(stages: list[Stage], until: str | None) -> list[Stage]:
    names = [s.name for s in stages]
    if until is None:
        return stages
    if until not in names:
        raise ValueError(f"--until {until!r}: unknown stage, expected one of {', '.join(names)}")
    return stages[: names.index(until) + 1]


def _prepare_all(stages: list[Stage], config: Any, ws: Workspace, videos: list[Video]) -> tuple[dict[str, dict],
                                                                                              dict[str, str]]:
    prepared, refused = {}, {}
    for stage in stages:
        try:
            if stage.check is not None:
                stage.check(ConfigView(config, stage.sections), videos, ws.root)
            prepared[stage.name] = prepare(stage, config, ws)
            store_prepared(stage, prepared[stage.name], ws)
        except StageRefused as e:
            refused[stage.name] = str(e)
    return prepared, refused


def run_stages(stages: list[Stage], config: Any, videos: list[Video], ws: Workspace, executor: Executor,
               until: str | None = None, stream=None) -> dict:
    """Run every stage in order (up to `until`); return per-stage counts after the run."""
    ws.check_confined([s.name for s in stages])
    selected = stages_until(stages, until)
    prepared, refused = _prepare_all(selected, config, ws, videos)
    if refused:
        summary = {s.name: ({"refused": refused[s.name]} if s.name in refused else {"not_run": True})
                   for s in selected}
        raise RunRefused("; ".join(refused.values()), {"stages": summary})
    run_id = time.strftime("%Y%m%dT%H%M%S") + "-" + uuid.uuid4().hex[:6]
    planner = Planner(stages, config, videos, ws)
    summary = {}
    outcomes: dict[str, list[Outcome]] = {s.name: [] for s in selected}
    started = time.time()
    try:
        for segment in _segments(selected, executor.streams):
            _run_segment(segment, planner, prepared, config, ws, executor, run_id, stream, outcomes)
            for stage in segment:
                plan = planner.plan(stage, prepared[stage.name])
                planner.settle(plan)
                retired = planner.retire(plan, run_id)
                summary[stage.name] = counts(plan, ws) | {"ran": len(outcomes[stage.name]), "retired": len(retired)}
    finally:  # an interrupted run keeps the figures of what it did
        save_run_stats(ws, run_id, outcomes, started, time.time())
    return {"run": run_id, "stages": summary}


def _streams(stage: Stage) -> bool:
    return isinstance(stage.items, (PerVideo, PerClip))


def _segments(stages: list[Stage], streaming: bool) -> list[list[Stage]]:
    """The stages in runs that execute together: consecutive per-video and per-clip stages when the
    executor streams, else each stage alone."""
    segments: list[list[Stage]] = []
    for stage in stages:
        if streaming and segments and _streams(stage) and all(_streams(s) for s in segments[-1]):
            segments[-1].append(stage)
        else:
            segments.append([stage])
    return segments


def _run_segment(segment: list[Stage], planner: Planner, prepared: dict[str, dict], config: Any, ws: Workspace,
                 executor: Executor, run_id: str, stream, outcomes: dict[str, list[Outcome]]) -> None:
    """Run the segment's pending and failed items, adding each item's outcome to `outcomes`. Items
    of a later stage join as the items they read are done (`Planner.reached`)."""
    submitted, counts_now = set(), {}
    initial: list[Task] = []

    def task_of(stage: Stage, p: PlannedItem) -> Task:
        submitted.add((stage.name, p.item.id))
        return Task(str(ws.root), stage, p.item, p.inputs, ConfigView(config, stage.sections), p.fingerprint, run_id,
                    retries=config.runner.retries)

    for stage in segment:
        ws.clear_tmp(stage.name)
        plan = planner.plan(stage, prepared[stage.name])
        planner.settle(plan)  # what is done already lets later stages of the segment plan their items now
        todo = [p for p in plan.items if p.state in (PENDING, FAILED)]
        counts_now[stage.name] = (len(todo), plan.count(DONE))
        initial.extend(task_of(stage, p) for p in todo)
    names = {s.name for s in segment}
    progress = RunProgress(counts_now, stream, upstream={s.name: [u for u in s.after if u in names] for s in segment},
                           workers=executor.workers)
    by_name = {s.name: s for s in segment}
    downstream = {s.name: [d for d in segment if s.name in d.after] for s in segment}

    def ready_after(stage: Stage, item: Item, fingerprint: str) -> list[Task]:
        """Tasks for the items that `item` of `stage`, now done, makes ready (and, for items that
        turn out to be done already, the items after those)."""
        planner.finished(stage, item, fingerprint)
        tasks = []
        for d in downstream[stage.name]:
            for candidate in planner.reached(d, stage, item):
                if (d.name, candidate.id) in submitted:
                    continue
                p = planner.plan_item(d, candidate, prepared[d.name])
                if p.state in (PENDING, FAILED):
                    progress.grow(d.name)
                    tasks.append(task_of(d, p))
                elif p.state == DONE:
                    submitted.add((d.name, candidate.id))
                    tasks.extend(ready_after(d, p.item, p.fingerprint))
        return tasks

    items = {(t.stage.name, t.item.id): t for t in initial}

    def on_outcome(o: Outcome) -> list[Task]:
        outcomes[o.stage].append(o)
        progress.update(o)
        task = items[(o.stage, o.item)]
        if not o.ok or len(segment) == 1:
            return []
        more = ready_after(by_name[o.stage], task.item, task.fingerprint)
        items.update({(t.stage.name, t.item.id): t for t in more})
        return more

    try:
        if len(segment) > 1:
            executor.run(initial, on_outcome, streaming=True)
        else:
            executor.run(initial, on_outcome)
    finally:
        progress.close()


def counts(plan: StagePlan, ws: Workspace) -> dict:
    reasons: Counter[str] = Counter()
    empty: Counter[str] = Counter()  # done items that yielded nothing, by the reason they give
    waiting: Counter[str] = Counter()  # blocked items, by the upstream stage whose result they lack
    for p in plan.items:
        if p.state == BLOCKED:
            waiting[p.blocked_by] += 1
        elif p.state == FAILED:
            reasons[(ws.failure(plan.stage.name, p.item.id) or {}).get("reason", "unknown")] += 1
        elif p.state == DONE:
            why = ((ws.record(plan.stage.name, p.item.id) or {}).get("result") or {}).get(EMPTY)
            if why:
                empty[str(why)] += 1
    return {
        "total": len(plan.items), DONE: plan.count(DONE), FAILED: plan.count(FAILED),
        PENDING: plan.count(PENDING), BLOCKED: plan.count(BLOCKED),
        "failure_reasons": [[r, n] for r, n in reasons.most_common(5)],
        EMPTY: sum(empty.values()), "empty_reasons": [[r, n] for r, n in empty.most_common(5)],
        "blocked_by": [[stage, n] for stage, n in waiting.most_common()],
    }


def describe_outputs(stage: Stage) -> dict:
    return {role: {"file": f.name, "kind": f.kind, "required": f.required} for role, f in stage.outputs.items()}


def pipeline_status(stages: list[Stage], config: Any, videos: list[Video], ws: Workspace,
                    until: str | None = None, verify: bool = False) -> dict:
    """Per stage: counts of done, failed, pending and blocked items, the commonest failure reasons and
    the files each item holds. Stages after `until` (not asked for by the run) are left out. It
    plans from what the last run's prepare found (known_prepared); `verify` prepares afresh."""
    planner = Planner(stages, config, videos, ws)
    out = {}
    for stage in stages_until(stages, until):
        try:
            prepared = known_prepared(stage, config, ws, verify)
        except StageRefused as e:
            out[stage.name] = {"refused": str(e), "outputs": describe_outputs(stage)}
            planner.fresh[stage.name], planner.planned[stage.name] = {}, {}
            continue
        plan = planner.plan(stage, prepared)
        planner.settle(plan)
        out[stage.name] = counts(plan, ws) | {"outputs": describe_outputs(stage),
                                               "last_run": last_run_stats(ws, stage.name)}
    return out
