"""A workspace as the queries see it (status, the review page, the dataset commands, the benches):
its up-to-date finished items, planned from the stored facts once per view. Stages are planned in
the recipe's order as far as a question needs, and each plan is kept, so asking for every stage of
a workspace costs one planning pass, not one per question."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..manifest import Video
from ..workspace import Workspace
from .plan import Planner, known_prepared
from .stage import Result, Stage


class WorkspaceView:
    def __init__(self, ws: Workspace, stages: list[Stage], config: Any, videos: list[Video]):
        self.ws, self.stages, self.config = ws, stages, config
        self._planner = Planner(stages, config, videos, ws)
        self._planned = 0  # how many of `stages`, from the first, are planned
        self._finished: dict[str, dict[str, Result]] = {}

    def done(self, stage_name: str) -> list[str]:
        """The ids of the stage's up-to-date finished items (not every folder on disk: an item the
        sources no longer yield, or a stale one, is not listed)."""
        names = [s.name for s in self.stages]
        if stage_name not in names:
            raise ValueError(f"stage {stage_name!r}: not one this workspace's recipe runs, expected one of "
                             f"{', '.join(names)}")
        for stage in self.stages[self._planned:names.index(stage_name) + 1]:
            plan = self._planner.plan(stage, known_prepared(stage, self.config, self.ws))
            self._planner.settle(plan)
            self._planned += 1
        return sorted(self._planner.fresh[stage_name])

    def finished(self, stage_name: str) -> dict[str, Result]:
        """The stage's up-to-date finished items, by id, with their records' results."""
        if stage_name not in self._finished:
            items = self.done(stage_name)
            declared = next(s for s in self.stages if s.name == stage_name).outputs
            self._finished[stage_name] = {
                item: Result(self.ws.item_dir(stage_name, item), self.ws.record(stage_name, item)["result"], declared)
                for item in items}
        return self._finished[stage_name]

    def outputs(self, stage_name: str, role: str) -> list[Path]:
        """The `role` files of the stage's finished items, sorted by item id."""
        return [result.path(role) for _, result in sorted(self.finished(stage_name).items())]
