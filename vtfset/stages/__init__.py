"""The registry: every stage, one module each, in the order they run. A new stage is one module
with a `STAGE` declaration (its settings and what it ships included) and one line in RECIPE
(docs/architecture.md, "Adding a stage"). A recipe (vtfset/recipe.py) runs all of them or the ones
its `stages` key lists."""

from __future__ import annotations

from ..runner import Stage
from . import agree, crop, encode, fit, identity, mesh, probe, render, review, shard, smooth, split, stats, track

RECIPE: list[Stage] = [
    probe.STAGE,     # per video: media facts
    track.STAGE,     # per video: shot cuts, face tracks, clips
    crop.STAGE,      # per clip: 512x512 30 fps crops, 16 kHz audio
    mesh.STAGE,      # per clip: dense landmarks, mouth opening, audio-visual sync
    encode.STAGE,    # per clip: raw FLAME/DECA coefficients
    fit.STAGE,       # per clip: jaw, expression, pose and camera fitted to the dense landmarks
    smooth.STAGE,    # per clip: the paper's weighted window
    agree.STAGE,     # per clip: the encoder's and the fit's jaw and head pose against the mesh's
    render.STAGE,    # per clip: QA renders, contact sheet, metrics, flags
    identity.STAGE,  # per subject: identity over its clips, far clips flagged
    review.STAGE,    # per clip: the reviewer's decision
    split.STAGE,     # whole dataset: subject-disjoint train / val / test
    shard.STAGE,     # per split: WebDataset shards
    stats.STAGE,     # whole dataset: the dataset folder, index.json, Table 1, histograms
]


def _check_registry() -> None:
    """Each stage reads only stages before it, so any list in registry order runs upstream first."""
    seen: set[str] = set()
    for stage in RECIPE:
        later = [up for up in stage.after if up not in seen]
        if later:
            raise TypeError(f"stage {stage.name!r} reads {later}, which the registry lists later or not at all")
        seen.add(stage.name)


_check_registry()


def declared_flags(stages: list[Stage] | None = None) -> list[tuple[str, object]]:
    """(stage name, vtfset.qa.flag.Flag) for every flag the stages declare, in registry order: what
    `vtfset qa flags` lists and `vtfset qa calibrate` measures."""
    return [(stage.name, flag) for stage in (RECIPE if stages is None else stages) for flag in stage.flags]


def stage_names() -> list[str]:
    return [s.name for s in RECIPE]


def by_name(name: str) -> Stage:
    for stage in RECIPE:
        if stage.name == name:
            return stage
    raise KeyError(f"unknown stage {name!r}, expected one of {', '.join(stage_names())}")
