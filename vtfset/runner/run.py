"""Running a recipe over a workspace, stage after stage, and reporting where it stands.

Every stage's `prepare` runs first, before any item of any stage, so a missing or broken model pack
refuses the run in seconds rather than after hours of media work. Then each stage in recipe order is
planned, its pending and failed items are handed to the executor, and it is planned again to count
what is done.
"""

from __future__ import annotations

import time
import uuid
from collections import Counter
from typing import Any, Protocol

from ..manifest import Video
from ..workspace import Workspace
from .execute import Outcome, Task
from .plan import BLOCKED, DONE, FAILED, PENDING, Planner, StagePlan, prepare
from .progress import StageProgress
from .stage import EMPTY, ConfigView, Stage, StageRefused


class Executor(Protocol):
    """Runs tasks somewhere and reports each outcome. It decides each task's Budget (threads, GPU)
    from the task's declared `stage.resources` and what it has, and calls `run_task(task, budget)`."""

    name: str

    def run(self, tasks: list[Task], on_outcome) -> None: ...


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


def _prepare_all(stages: list[Stage], config: Any, ws: Workspace) -> tuple[dict[str, dict], dict[str, str]]:
    prepared, refused = {}, {}
    for stage in stages:
        try:
            prepared[stage.name] = prepare(stage, config, ws)
        except StageRefused as e:
            refused[stage.name] = str(e)
    return prepared, refused


def run_stages(stages: list[Stage], config: Any, videos: list[Video], ws: Workspace, executor: Executor,
               until: str | None = None, stream=None) -> dict:
    """Run every stage in order (up to `until`); return per-stage counts after the run."""
    selected = stages_until(stages, until)
    prepared, refused = _prepare_all(selected, config, ws)
    if refused:
        summary = {s.name: ({"refused": refused[s.name]} if s.name in refused else {"not_run": True})
                   for s in selected}
        raise RunRefused("; ".join(refused.values()), {"stages": summary})
    run_id = time.strftime("%Y%m%dT%H%M%S") + "-" + uuid.uuid4().hex[:6]
    planner = Planner(stages, config, videos, ws)
    summary = {}
    for stage in selected:
        ws.clear_tmp(stage.name)
        plan = planner.plan(stage, prepared[stage.name])
        todo = [p for p in plan.items if p.state in (PENDING, FAILED)]
        progress = StageProgress(stage.name, len(todo), plan.count(DONE), stream)
        view = ConfigView(config, stage.config)
        tasks = [Task(str(ws.root), stage, p.item, p.inputs, view, p.fingerprint, run_id,
                      retries=config.runner.retries) for p in todo]
        outcomes: list[Outcome] = []

        def on_outcome(o: Outcome) -> None:
            outcomes.append(o)
            progress.update(o)

        try:
            executor.run(tasks, on_outcome)
        finally:
            progress.close()
        plan = planner.plan(stage, prepared[stage.name])
        planner.settle(plan)
        retired = planner.retire(plan, run_id)
        summary[stage.name] = counts(plan, ws) | {"ran": len(outcomes), "retired": len(retired)}
    return {"run": run_id, "stages": summary}


def counts(plan: StagePlan, ws: Workspace) -> dict:
    reasons: Counter[str] = Counter()
    empty: Counter[str] = Counter()  # done items that yielded nothing, by the reason they give
    for p in plan.items:
        if p.state == FAILED:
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
    }


def describe_outputs(stage: Stage) -> dict:
    return {role: {"file": f.name, "kind": f.kind, "required": f.required} for role, f in stage.outputs.items()}


def pipeline_status(stages: list[Stage], config: Any, videos: list[Video], ws: Workspace,
                    until: str | None = None) -> dict:
    """Per stage: counts of done, failed, pending and blocked items, the commonest failure reasons and
    the files each item holds. Stages after `until` (not asked for by the run) are left out."""
    planner = Planner(stages, config, videos, ws)
    out = {}
    for stage in stages_until(stages, until):
        try:
            prepared = prepare(stage, config, ws)
        except StageRefused as e:
            out[stage.name] = {"refused": str(e), "outputs": describe_outputs(stage)}
            planner.fresh[stage.name], planner.planned[stage.name] = {}, {}
            continue
        plan = planner.plan(stage, prepared)
        planner.settle(plan)
        out[stage.name] = counts(plan, ws) | {"outputs": describe_outputs(stage)}
    return out


def done_items(stages: list[Stage], config: Any, videos: list[Video], ws: Workspace, stage_name: str) -> list[str]:
    """The ids of the up-to-date finished items of one stage (not every folder on disk: an item
    the sources no longer yield, or a stale one, is not listed)."""
    planner = Planner(stages, config, videos, ws)
    for stage in stages_until(stages, stage_name):
        plan = planner.plan(stage, prepare(stage, config, ws))
        planner.settle(plan)
    return sorted(planner.fresh[stage_name])
