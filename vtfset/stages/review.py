"""The review stage: a QA reviewer's decision on each clip, as the pipeline sees it.

Reviewers decide in the browser (`vtfset qa serve W`); their decisions are appended to
W/qa/decisions.jsonl, the last one per clip winning. This stage turns each clip's latest decision
into its record: accepted, rejected, or unreviewed. Each clip's fingerprint covers only its own
decision, so a new decision on one clip reruns that clip's review and the shards of its split, and
nothing else. The shard stage reads these records: rejected clips never enter a shard.
"""

from __future__ import annotations

from pathlib import Path
from typing import TypedDict

from ..qa.decisions import DecisionLogError, decisions_path, load_decisions
from ..runner import FACT, FACTS, Budget, ConfigView, Item, Result, Stage, StageRefused
from . import track

VERSION = "1"
VERDICTS = {"accept": "accepted", "reject": "rejected"}
UNREVIEWED = "unreviewed"


class ReviewResult(TypedDict):
    """What split and the shards read of a clip's record."""
    verdict: str  # accepted, rejected or unreviewed
    flags: list
    suspicion: float | None


def prepare(config: ConfigView, workspace: Path) -> dict:
    try:
        decisions = load_decisions(decisions_path(workspace))
    except DecisionLogError as e:
        raise StageRefused(f"review: {e}") from None
    return {FACTS: {clip: {"verdict": d.verdict, "note": d.note, "reviewer": d.reviewer, "time": d.time}
                    for clip, d in decisions.items()}}


def run(item: Item, inputs: dict[str, Result], config: ConfigView, out: Path, budget: Budget) -> dict:
    decision = item.data.get(FACT)
    render = inputs["render"].result
    verdict = VERDICTS[decision["verdict"]] if decision else UNREVIEWED
    return {"verdict": verdict, "decision": decision, "flags": render.get("flags", []),
            "suspicion": render.get("suspicion")}


STAGE = Stage(name="review", version=VERSION, run=run,
              result=ReviewResult, after=("render",), items=track.CLIPS, prepare=prepare)
