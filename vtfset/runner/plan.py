"""Planning: which items a stage has, what each reads, and whether it is done, failed, pending or
blocked.

For each stage the planner lists its items, resolves the upstream results each item reads, computes
its fingerprint and sorts it: done (a record with the current fingerprint and every declared file
present), failed (a failure record with it), blocked (an upstream result is missing) or pending.
Only failed and pending items run; a rerun after a crash, a kill or a config change therefore redoes
exactly the work that is missing or stale.
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

from ..manifest import SAFE_ID, SAFE_ID_TEXT, Video
from ..workspace import PREPARED, Workspace, WorkspaceError
from .fingerprint import item_fingerprint
from .stage import (DATASET, DIR, FACT, FACTS, ConfigView, Item, Listed, PerClip, PerGroup, PerVideo, Result, Stage,
                    result_problem)

DONE, FAILED, PENDING, BLOCKED = "done", "failed", "pending", "blocked"


@dataclass
class PlannedItem:
    item: Item
    fingerprint: str
    state: str
    inputs: dict[str, Any] = field(default_factory=dict)  # upstream name -> Result, or {id: Result} for groups
    blocked_by: str = ""


@dataclass
class StagePlan:
    stage: Stage
    items: list[PlannedItem]

    def count(self, state: str) -> int:
        return sum(p.state == state for p in self.items)

    def fresh(self) -> dict[str, str]:
        return {p.item.id: p.fingerprint for p in self.items if p.state == DONE}


class Planner:
    """Plans stages in recipe order, remembering what each planned stage has fresh, so that the
    next stage's items and inputs can be resolved against it."""

    def __init__(self, stages: list[Stage], config: Any, videos: list[Video], ws: Workspace):
        self.by_name = {s.name: s for s in stages}
        self.config, self.videos, self.ws = config, videos, ws
        self.fresh: dict[str, dict[str, str]] = {}  # stage -> {item id: fingerprint} of done items
        self.planned: dict[str, dict[str, Item]] = {}  # stage -> {item id: item}
        self.group_of: dict[str, dict[str, str]] = {}  # a Listed stage -> {member id: group id}

    # -- items -----------------------------------------------------------------------------------
    def items(self, stage: Stage) -> list[Item]:
        kind = stage.items
        if isinstance(kind, PerVideo):
            return [Item(v.video_id, v) for v in self.videos]
        if isinstance(kind, PerClip):
            return self._clips(kind)
        if isinstance(kind, PerGroup):
            return self._groups(stage.name, kind)
        if isinstance(kind, Listed):
            return self._listed(stage.name, kind)
        raise TypeError(f"stage {stage.name}: unknown item kind {kind!r}")

    def _clips(self, kind: PerClip) -> list[Item]:
        items = []
        for v in self.videos:
            if v.video_id not in self.fresh.get(kind.lister, {}):
                continue  # the lister's own record says why (failed or blocked there)
            record = self.ws.record(kind.lister, v.video_id)
            for entry in self._entries(record, kind.lister, v.video_id, kind.key):
                items.append(Item(entry["id"], v, entry))
        return items

    def _entries(self, record: dict, stage: str, item: str, key: str) -> list[dict]:
        """The sub-items a record lists, each {"id": a safe name, ...}; a damaged list is an error
        naming the record, since the ids become folder names."""
        entries = record["result"].get(key, [])
        where = self.ws.record_path(stage, item)
        if not isinstance(entries, list):
            raise WorkspaceError(f"damaged workspace: {where}: result.{key} is not a list")
        for n, entry in enumerate(entries):
            if not isinstance(entry, dict) or not isinstance(entry.get("id"), str) or not SAFE_ID.match(entry["id"]):
                raise WorkspaceError(f"damaged workspace: {where}: result.{key}[{n}] has no safe id "
                                     f"({SAFE_ID_TEXT})")
        return entries

    def _groups(self, name: str, kind: PerGroup) -> list[Item]:
        over = self.planned.get(kind.over, {})
        groups: dict[str, list[Item]] = defaultdict(list)
        for item_id in sorted(self.fresh.get(kind.over, {})):
            member = over[item_id]
            groups[self._group_id(kind, member)].append(member)
        return [Item(gid, None, {"members": [m.id for m in members]}, tuple(members))
                for gid, members in sorted(groups.items())]

    @staticmethod
    def _group_id(kind: PerGroup, member: Item) -> str:
        if kind.by == DATASET:
            return DATASET
        if kind.by == "subject":
            if member.video is None:
                raise TypeError("a per-subject group needs video or clip members")
            return member.video.subject_id
        return kind.by(member)

    def _listed(self, name: str, kind: Listed) -> list[Item]:
        leaves = self._leaves()
        items, group_of = [], {}
        for group_id in sorted(self.fresh.get(kind.lister, {})):
            record = self.ws.record(kind.lister, group_id)
            for entry in self._entries(record, kind.lister, group_id, kind.key):
                members = tuple(leaves[m] for m in sorted(entry.get("members", [])) if m in leaves)
                for m in members:
                    group_of[m.id] = entry["id"]
                data = {k: v for k, v in entry.items() if k != "members"} | {"members": [m.id for m in members]}
                items.append(Item(entry["id"], None, data, members))
        self.group_of[name] = group_of
        return sorted(items, key=lambda i: i.id)

    def _leaves(self) -> dict[str, Item]:
        """Every video and clip item planned so far: what a listed group can name as members."""
        leaves: dict[str, Item] = {}
        for items in self.planned.values():
            for item in items.values():
                if not item.is_group:
                    leaves.setdefault(item.id, item)
        return leaves

    # -- inputs ----------------------------------------------------------------------------------
    def upstream_keys(self, upstream: Stage, item: Item, kind_of_item) -> set[str | None]:
        """The ids of `upstream`'s items that `item` reads."""
        if kind_of_item == upstream.items:
            return {item.id}
        if item.is_group:
            keys: set[str | None] = set()
            for member in item.members:
                keys |= self.upstream_keys(upstream, member, None)
            return keys
        kind = upstream.items
        if isinstance(kind, PerVideo):
            return {item.video.video_id}
        if isinstance(kind, PerClip):
            return {item.id}
        if isinstance(kind, PerGroup):
            return {self._group_id(kind, item)}
        return {self.group_of.get(upstream.name, {}).get(item.id)}

    def result(self, stage_name: str, item_id: str) -> Result:
        stage = self.by_name[stage_name]
        record = self.ws.record(stage_name, item_id)
        return Result(self.ws.item_dir(stage_name, item_id), record["result"], stage.outputs, record["fingerprint"],
                      stage.ships)

    # -- planning --------------------------------------------------------------------------------
    def plan(self, stage: Stage, prepared: dict) -> StagePlan:
        return StagePlan(stage, [self.plan_item(stage, item, prepared) for item in self.items(stage)])

    def plan_item(self, stage: Stage, item: Item, prepared: dict) -> PlannedItem:
        """One item's inputs, fingerprint and state, against what the planner knows is fresh."""
        upstream_fps: dict[str, Any] = {}
        inputs: dict[str, Any] = {}
        for name in stage.after:
            up = self.by_name[name]
            keys = self.upstream_keys(up, item, stage.items)
            fresh = self.fresh.get(name, {})
            if None in keys or any(k not in fresh for k in keys):
                return PlannedItem(item, "", BLOCKED, blocked_by=name)
            if item.is_group:
                upstream_fps[name] = {k: fresh[k] for k in sorted(keys)}
                inputs[name] = {k: self.result(name, k) for k in sorted(keys)}
            else:
                (key,) = keys
                upstream_fps[name] = fresh[key]
                inputs[name] = self.result(name, key)
        facts = prepared.get(FACTS)
        if facts is not None:
            # An input the workspace holds per item (a reviewer's decision): only its own fact
            # goes into the item's fingerprint, so one new decision reruns one item.
            item = dataclasses.replace(item, data={**item.data, FACT: facts.get(item.id)})
        shared = {k: v for k, v in prepared.items() if k != FACTS}
        fp = item_fingerprint(stage, item, self.config, upstream_fps, shared)
        return PlannedItem(item, fp, self._state(stage, item, fp), inputs)

    # -- streaming: the items a finished item makes ready ------------------------------------------
    def finished(self, stage: Stage, item: Item, fingerprint: str) -> None:
        """Record that `item` of `stage` is now done with `fingerprint` (as settle does for a plan)."""
        self.fresh.setdefault(stage.name, {})[item.id] = fingerprint
        self.planned.setdefault(stage.name, {})[item.id] = item

    def reached(self, downstream: Stage, upstream: Stage, item: Item) -> list[Item]:
        """The items of `downstream` (a per-video or per-clip stage) that read `item` of `upstream`:
        the same video or clip, or the clips its video has (from the clip lister's record)."""
        kind = downstream.items
        if kind == upstream.items:
            return [item]
        if isinstance(kind, PerClip) and item.video is not None:
            if item.video.video_id not in self.fresh.get(kind.lister, {}):
                return []
            record = self.ws.record(kind.lister, item.video.video_id)
            return [Item(e["id"], item.video, e)
                    for e in self._entries(record, kind.lister, item.video.video_id, kind.key)]
        return []

    def _state(self, stage: Stage, item: Item, fp: str) -> str:
        record = self.ws.record(stage.name, item.id)
        # A record whose result breaks the stage's contract (edited or damaged since it was written)
        # is not done: the item reruns, and no query reads it.
        if (record is not None and record.get("fingerprint") == fp and self._files_present(stage, item)
                and not result_problem(stage, record["result"])):
            return DONE
        failure = self.ws.failure(stage.name, item.id)
        if failure is not None and failure.get("fingerprint") == fp:
            return FAILED
        return PENDING

    def _files_present(self, stage: Stage, item: Item) -> bool:
        folder = self.ws.item_dir(stage.name, item.id)
        return all(((folder / f.name).is_dir() if f.kind == DIR else (folder / f.name).is_file())
                   for f in stage.outputs.values() if f.required)

    def retire(self, plan: StagePlan, run: str) -> list[str]:
        """Move aside the finished items of `plan`'s stage that nothing lists any more: clips a video's
        fresh track no longer yields, groups with no members left. Videos dropped from the manifest
        keep their items (a run over part of a corpus is normal)."""
        stage, kind = plan.stage, plan.stage.items
        if isinstance(kind, PerVideo) or not self.ws.stage_dir(stage.name).is_dir():
            return []
        planned = {p.item.id for p in plan.items}
        listed_videos = set(self.fresh.get(kind.lister, {})) if isinstance(kind, PerClip) else set()
        retired = []
        for child in sorted(self.ws.stage_dir(stage.name).iterdir()):
            if child.name.startswith((".", "_")) or child.name in planned or not SAFE_ID.match(child.name):
                continue
            record = self.ws.record(stage.name, child.name)
            if record is None or (isinstance(kind, PerClip) and record.get("video_id") not in listed_videos):
                continue
            self.ws.retire(stage.name, child.name, run)
            retired.append(child.name)
        return retired

    def settle(self, plan: StagePlan) -> None:
        """Remember what `plan`'s stage has fresh, for the stages after it."""
        self.fresh[plan.stage.name] = plan.fresh()
        self.planned[plan.stage.name] = {p.item.id: p.item for p in plan.items}


PER_ITEM = "_per_item_facts"  # in a stored prepared: the stage's prepare also gave FACTS


def prepare(stage: Stage, config: Any, ws: Workspace) -> dict:
    """The stage's `prepare` (it may load its models: seconds), or {} for a stage without one."""
    return stage.prepare(ConfigView(config, stage.sections), ws.root) if stage.prepare is not None else {}


def store_prepared(stage: Stage, prepared: dict, ws: Workspace) -> None:
    """Keep what a run's `prepare` found in the workspace, for the queries that plan later."""
    if stage.prepare is not None:
        ws.save_stage_file(stage.name, PREPARED,
                           {k: v for k, v in prepared.items() if k != FACTS} | {PER_ITEM: FACTS in prepared})


def known_prepared(stage: Stage, config: Any, ws: Workspace, verify: bool = False) -> dict:
    """What a query plans with: the facts the last run's `prepare` stored, so `status`, the review
    page and the dataset commands never load a model pack (a reviewer may not have it). A stage
    whose prepare reads per-item facts from the workspace (the review decisions) is asked again,
    as is one never run with this version; `verify` asks every stage again (and so sees a pack
    that changed on disk since the run)."""
    if stage.prepare is None:
        return {}
    stored = None if verify else ws.load_stage_file(stage.name, PREPARED)
    if stored is None or stored.get(PER_ITEM) is not False:
        return prepare(stage, config, ws)
    return {k: v for k, v in stored.items() if k != PER_ITEM}
