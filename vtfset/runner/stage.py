"""The stage API: what a stage declares, and what it is handed when it runs one item.

A stage is a plain function

    run(item: Item, inputs: dict[str, Result | dict[str, Result]], config: ConfigView, out: Path,
        budget: Budget) -> dict

that writes the files it declares into `out` (a fresh temporary folder) and returns a JSON-able
result, which becomes the item's record. It raises ItemError for bad input it recognises; any
other exception is recorded as an unexpected failure of that item. Scheduling, caching, records and
retries are the runner's business, never the stage's.

What an item is, the stage declares with `items`:

    PerVideo()                         one item per manifest video
    PerClip("track", "clips")          the sub-items a per-video stage lists in its record
    PerGroup("smooth", by="subject")   a group of finished items of an upstream stage: one per
                                       subject, or one for the whole dataset (by="dataset")
    Listed("split", "splits")          the groups another stage lists in its record, each entry
                                       {"id": ..., "members": [item ids]}

A per-item stage gets one Result per upstream stage. A group stage gets, per upstream stage, a dict
{upstream item id: Result} of every upstream item its members reach (a shard of the train split
reading `identity` gets one Result per subject in that split).
"""

from __future__ import annotations

import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Union

from ..manifest import Video


class ItemError(Exception):
    """A failure of one item with a short machine-readable reason (e.g. 'not_a_video', 'no_audio')."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


class StageRefused(Exception):
    """The stage cannot run at all with this config; no item of it is attempted."""


@dataclass(frozen=True)
class Item:
    """One unit of work: a video, a clip an upstream stage listed, or a group of such items."""

    id: str
    video: Video | None  # None for a group
    data: dict = field(default_factory=dict)  # what the listing stage said about this item
    members: tuple["Item", ...] = ()  # a group's videos or clips, sorted by id

    @property
    def is_group(self) -> bool:
        return self.video is None


@dataclass(frozen=True)
class File:
    """One file a stage writes into each item's folder. Downstream code asks for it by role."""

    name: str
    kind: str  # what it holds: "video/mp4", "audio/wav", "npz", "image/png", "json", ..., or DIR (a folder)
    required: bool = True  # an optional file (a full overlay video) may be absent from finished work


@dataclass(frozen=True)
class Ship:
    """One array a stage's output adds to each shard sample's npz: `key` of its npz output `role`,
    under the sample's name `member` (docs/data-format.md lists them from these declarations)."""

    member: str
    role: str
    key: str
    trailing: tuple[int, ...] = ()  # the shape after the frame axis
    dtype: str = "float32"
    help: str = ""


@dataclass(frozen=True)
class Result:
    """A finished upstream item: its folder, its record's result and the files its stage declared."""

    dir: Path
    result: dict
    files: dict[str, File] = field(default_factory=dict)
    fingerprint: str = ""  # of the finished item: provenance for what is made from it
    ships: tuple[Ship, ...] = ()  # what its stage adds to each shard sample

    def path(self, role: str) -> Path:
        if role not in self.files:
            raise KeyError(f"{self.dir}: its stage declares no {role!r} output "
                           f"(it declares {', '.join(sorted(self.files)) or 'none'})")
        return self.dir / self.files[role].name


@dataclass(frozen=True)
class Resources:
    """What one item of a stage needs; executors schedule by it (Ray asks for it per task)."""

    threads: int = 1  # CPU threads the item can use well
    memory_mb: int = 1024  # peak resident memory of one item, roughly
    gpu: bool = False  # the item runs faster on a GPU when one is offered


@dataclass(frozen=True)
class Budget:
    """What the executor gives one task: the threads its own pools may use, and whether it has a GPU."""

    threads: int = 1
    gpu: bool = False


# -- what an item is ---------------------------------------------------------------------------
@dataclass(frozen=True)
class PerVideo:
    pass


@dataclass(frozen=True)
class PerClip:
    lister: str  # the per-video stage whose record lists the clips
    key: str = "clips"  # the list in its result, entries {"id": ..., ...}


@dataclass(frozen=True)
class PerGroup:
    over: str  # the stage whose finished items are grouped
    by: str | Callable[[Item], str] = "dataset"  # "subject", "dataset", or item -> group id


@dataclass(frozen=True)
class Listed:
    lister: str  # an aggregate stage whose record lists groups
    key: str  # the list in its result, entries {"id": ..., "members": [item ids]}


ItemKind = Union[PerVideo, PerClip, PerGroup, Listed]
DATASET = "dataset"  # the id of the one item of a whole-dataset stage
DIR = "dir"  # the kind of a declared output that is a folder (shards, frame images)
FACTS, FACT = "facts", "fact"  # per-item inputs from `prepare` (see Stage.prepare)
# A finished item that yielded nothing (a video with no usable clip) says why under this key of its
# result; `status` counts such items by that reason, beside done and failed.
EMPTY = "empty"


class ConfigView:
    """The config sections a stage declared, and nothing else: reading an undeclared section would
    make the fingerprint miss a dependency, so it is an error."""

    def __init__(self, config: Any, sections: tuple[str, ...]):
        self._config, self._sections = config, sections

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        if name not in self._sections:
            raise AttributeError(f"config section {name!r} was not declared by this stage "
                                 f"(declared: {', '.join(self._sections) or 'none'})")
        return getattr(self._config, name)

    def __getstate__(self) -> dict:
        return {"c": self._config, "s": self._sections}

    def __setstate__(self, state: dict) -> None:
        self._config, self._sections = state["c"], state["s"]


StageRun = Callable[[Item, dict, ConfigView, Path, Budget], dict]


@dataclass(frozen=True)
class Stage:
    name: str
    version: str  # bump when the stage's output for the same input changes
    run: StageRun
    config: tuple[str, ...] = ()  # config sections the stage reads (part of its fingerprint)
    after: tuple[str, ...] = ()  # upstream stages whose outputs it reads
    items: ItemKind = PerVideo()
    outputs: dict[str, File] = field(default_factory=dict)  # role -> file, every file it writes
    resources: Resources = Resources()
    # Called once, with the workspace folder, before any item of any stage is planned. It refuses the
    # whole stage by raising StageRefused (a model that misses its contract, a damaged model pack),
    # and what it returns — e.g. the checksums of the models the stage will load — is part of every
    # item's fingerprint, except under FACTS: {item id: fact}, each item's own input from the
    # workspace (a reviewer's decision), which reaches that item alone as item.data[FACT].
    prepare: Callable[[ConfigView, Path], dict] | None = None
    # Called once with the manifest's videos and the workspace folder, before any item of any stage
    # runs: it refuses (StageRefused) what the manifest alone shows the run cannot do, so that no
    # media work is spent first (the split stage: fewer subjects than splits; the probe stage: too
    # little free disk for what the run will write).
    check: Callable[[ConfigView, list, Path], None] | None = None
    # The stage's own config section, named after the stage: a `vtfset.settings.section` of
    # `setting` fields, joined into the recipe's PipelineConfig (vtfset/recipe.py) and its docs table.
    # Such a stage reads it as config.<name>; it is part of its fingerprint like any declared section.
    settings: type | None = None
    ships: tuple[Ship, ...] = ()  # arrays of its outputs that every shard sample carries
    # The keys of its result that later stages and the queries read, as a TypedDict (e.g. the crop
    # stage's CropResult: frames, fps, start_s, ...): the declared contract between stages. The runner
    # checks each finished item's result against it (key present, value of the declared type); a
    # result that breaks it fails the item as `output_contract`, so a reader never finds a key missing.
    result: type | None = None
    # The QA flags it raises (vtfset.qa.flag.Flag: name, figure, threshold, direction, meaning): a
    # result's "flags" may hold only these and the flags of the results it read.
    flags: tuple = ()

    @property
    def sections(self) -> tuple[str, ...]:
        """Every config section the stage reads: its declared ones and its own."""
        return self.config + ((self.name,) if self.settings is not None else ())

    @property
    def is_aggregate(self) -> bool:
        return isinstance(self.items, (PerGroup, Listed))


def result_problem(stage: Stage, result: dict) -> str:
    """What breaks the stage's declared result contract (Stage.result), or ""."""
    if stage.result is None:
        return ""
    hints = typing.get_type_hints(stage.result)
    for key in sorted(stage.result.__required_keys__):
        if key not in result:
            return f"{stage.name}: the result lacks {key!r}, which its {stage.result.__name__} declares"
        if not _is_a(result[key], hints[key]):
            return (f"{stage.name}: the result's {key!r} is {type(result[key]).__name__} {result[key]!r:.60}, "
                    f"its {stage.result.__name__} declares {hints[key]}")
    return ""


def flag_problem(stage: Stage, result: dict, inputs: dict) -> str:
    """A flag in the result's "flags" that neither the stage declares (Stage.flags) nor any result it
    read carries, or "": every flag a reviewer sees has one declaration (`vtfset qa flags`)."""
    raised = result.get("flags") or []
    if not isinstance(raised, list):
        return ""  # the result contract says what "flags" must be
    known = {f.name for f in stage.flags} | _carried_flags(inputs)
    unknown = [f for f in raised if not (isinstance(f, str) and f in known)]
    if unknown:
        return (f"{stage.name}: the result raises {', '.join(map(repr, unknown))}, which the stage does not declare "
                "in its Stage.flags (vtfset.qa.flag.Flag)")
    return ""


def _carried_flags(value) -> set:
    """Every flag named in the "flags" lists anywhere in the upstream results (a per-video stage
    keeps its clips' flags in their entries)."""
    if isinstance(value, Result):
        return _carried_flags(value.result)
    if isinstance(value, dict):
        found = {f for f in value["flags"] if isinstance(f, str)} if isinstance(value.get("flags"), list) else set()
        return found.union(*(_carried_flags(v) for k, v in value.items() if k != "flags"))
    if isinstance(value, list):
        return set().union(*(_carried_flags(v) for v in value))
    return set()


def _is_a(value, declared) -> bool:
    options = typing.get_args(declared) if isinstance(declared, types.UnionType) else (declared,)
    for option in options:
        option = typing.get_origin(option) or option
        if option is type(None) and value is None:
            return True
        if option is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            return True
        if option is int and isinstance(value, int) and not isinstance(value, bool):
            return True
        if option not in (float, int, type(None)) and isinstance(value, option):
            return True
    return False
