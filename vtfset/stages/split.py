"""The split stage: the whole dataset's subjects into train / val / test, no subject in two splits.

Deterministic from the subject ids and `split.seed`, balanced by hours (or clips, or subjects) as
`split.*` asks, with the manifest's `split` column pinning a subject (vtfset/dataset/split.py has the
rule). A split that would end empty, with too few subjects, is an error naming the counts. The
record lists each split's clips: the shard stage makes one item of each.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import TypedDict

from ..dataset.config import SplitConfig
from ..dataset.split import SplitError, SubjectInfo, assign_splits, split_sizes
from ..runner import Budget, ConfigView, Item, ItemError, PerGroup, Result, Stage, StageRefused

VERSION = "1"


class SplitResult(TypedDict):
    splits: list  # {"id": train|val|test, "members": [clip ids], ...}: the shard stage's items


def _pinned(clips: list[Item], subject: str) -> str | None:
    pins = {c.video.split for c in clips if c.video.split}
    if len(pins) > 1:
        raise ItemError("conflicting_split", f"subject {subject}: the manifest puts its videos in different "
                                             f"splits ({', '.join(sorted(pins))}); a subject must stay in one")
    return next(iter(pins), None)


def check(config: ConfigView, videos: list, root: Path) -> None:
    """Refuse before any media work a split the manifest's subjects cannot fill (every split with a
    positive ratio needs a subject of its own) or a subject pinned to two splits. Which subjects
    yield clips is known only later; this refuses only what no video's outcome could change."""
    pins: dict[str, set[str]] = defaultdict(set)
    for v in videos:
        pins[v.subject_id] |= {v.split} if v.split else set()
    for subject, pinned in sorted(pins.items()):
        if len(pinned) > 1:
            raise StageRefused(f"split: subject {subject}: the manifest puts its videos in different splits "
                               f"({', '.join(sorted(pinned))}); a subject must stay in one")
    subjects = {s: SubjectInfo(clips=1, seconds=1.0, forced_split=next(iter(p), None)) for s, p in pins.items()}
    try:
        assign_splits(subjects, config.split.ratios(), config.split.seed, "subjects")
    except SplitError as e:
        raise StageRefused(f"split: the manifest has {len(subjects)} subject(s): {e}") from None


def run(item: Item, inputs: dict[str, dict[str, Result]], config: ConfigView, out: Path, budget: Budget) -> dict:
    crops = inputs["crop"]
    by_subject: dict[str, list[Item]] = defaultdict(list)
    for clip in item.members:
        by_subject[clip.video.subject_id].append(clip)
    subjects = {s: SubjectInfo(clips=len(clips), seconds=sum(crops[c.id].result["seconds"] for c in clips),
                               forced_split=_pinned(clips, s))
                for s, clips in sorted(by_subject.items())}
    cfg = config.split
    try:
        assignment = assign_splits(subjects, cfg.ratios(), cfg.seed, cfg.balance)
    except SplitError as e:
        raise ItemError("split_impossible", f"{len(subjects)} subject(s), {len(item.members)} clip(s): {e}") from None
    splits = [{"id": name, "members": sorted(c.id for s, clips in by_subject.items() if assignment[s] == name
                                             for c in clips)}
              for name in cfg.ratios() if cfg.ratios()[name] > 0]
    return {"splits": splits, "assignment": dict(sorted(assignment.items())),
            "sizes": split_sizes(subjects, assignment)}


# Over the rendered clips, not the reviewed ones: a reviewer's decision must not move subjects
# between splits (nor rerun every split's shards); the shard stage applies the decisions.
STAGE = Stage(name="split", version=VERSION, run=run,
              result=SplitResult, settings=SplitConfig, after=("render", "crop"),
              items=PerGroup("render", by="dataset"), check=check)
