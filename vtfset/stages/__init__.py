"""The recipe's stages, one module each, in the order they run. A new stage is one module with a
`STAGE` declaration and one line in RECIPE (docs/architecture.md, "Adding a stage")."""

from __future__ import annotations

from pathlib import Path

from ..runner import Result, Stage, done_items
from ..runner.session import load_workspace
from ..workspace import Workspace
from . import agree, crop, encode, identity, mesh, probe, render, review, shard, smooth, split, stats, track

RECIPE: list[Stage] = [
    probe.STAGE,     # per video: media facts
    track.STAGE,     # per video: shot cuts, face tracks, clips
    crop.STAGE,      # per clip: 512x512 30 fps crops, 16 kHz audio
    mesh.STAGE,      # per clip: dense landmarks, mouth opening, audio-visual sync
    encode.STAGE,    # per clip: raw FLAME/DECA coefficients
    smooth.STAGE,    # per clip: the paper's weighted window
    agree.STAGE,     # per clip: the encoder's jaw and head pose against the mesh's
    render.STAGE,    # per clip: QA renders, contact sheet, metrics, flags
    identity.STAGE,  # per subject: identity over its clips, far clips flagged
    review.STAGE,    # per clip: the reviewer's decision
    split.STAGE,     # whole dataset: subject-disjoint train / val / test
    shard.STAGE,     # per split: WebDataset shards
    stats.STAGE,     # whole dataset: the dataset folder, index.json, Table 1, histograms
]


def stage_names() -> list[str]:
    return [s.name for s in RECIPE]


def by_name(name: str) -> Stage:
    for stage in RECIPE:
        if stage.name == name:
            return stage
    raise KeyError(f"unknown stage {name!r}, expected one of {', '.join(stage_names())}")


def output_path(workdir: str | Path, stage: str, item: str, role: str) -> Path:
    """Where a finished item of `stage` keeps its `role` output (benches and tools use this, never a
    literal file name)."""
    return Workspace(workdir).item_dir(stage, item) / by_name(stage).outputs[role].name


def finished(workdir: str | Path, stage: str) -> dict[str, Result]:
    """Every up-to-date finished item of `stage` in a workspace (not every folder on disk: a stale
    item, or one its source no longer yields, is left out), by item id."""
    ws, config, videos, _ = load_workspace(workdir)
    declared = by_name(stage).outputs
    return {item: Result(ws.item_dir(stage, item), ws.record(stage, item)["result"], declared)
            for item in done_items(RECIPE, config, videos, ws, stage)}


def finished_outputs(workdir: str | Path, stage: str, role: str) -> list[Path]:
    """The `role` files of every up-to-date finished item of `stage`, sorted by item id."""
    return [result.path(role) for _, result in sorted(finished(workdir, stage).items())]
