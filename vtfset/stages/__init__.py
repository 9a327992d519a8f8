"""The registry: every stage, one module each, in the order they run. A new stage is one module
with a `STAGE` declaration (its settings and what it ships included) and one line in RECIPE
(docs/architecture.md, "Adding a stage"). A recipe runs all of them or the ones its `stages` key
lists, checked here before any work."""

from __future__ import annotations

from pathlib import Path

from ..config import ConfigError, assemble
from ..dataset.shards import INDEX
from ..runner import DATASET, Result, Stage, WorkspaceView
from ..runner.session import load_workspace
from ..workspace import Workspace, WorkspaceError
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


# The recipe's config: config.py's sections and each stage's own (vtfset.config.PipelineConfig).
PipelineConfig = assemble(tuple((s.name, s.settings) for s in RECIPE if s.settings is not None))


def stage_names() -> list[str]:
    return [s.name for s in RECIPE]


def recipe_stages(config) -> list[Stage]:
    """The stages a recipe runs, in the registry's order: all, or those its `stages` key names.

    Refused in one line (ConfigError) before any work: an unknown or repeated name, a listed stage
    that reads one the list lacks (naming both, so a recipe without Face Mesh learns which stages
    need it), or a config section no recipe has."""
    names = list(config.stages) or stage_names()
    known = {s.name: s for s in RECIPE}
    for name in names:
        if name not in known:
            raise ConfigError(f"stages: unknown stage {name!r}, expected some of {', '.join(stage_names())}")
    if len(set(names)) != len(names):
        raise ConfigError(f"stages: {next(n for n in names if names.count(n) > 1)!r} is listed twice")
    chosen = [s for s in RECIPE if s.name in names]
    for stage in chosen:
        for up in stage.after:
            if up not in names:
                raise ConfigError(f"stages: {stage.name!r} reads {up!r}, which the list lacks: add {up!r} or "
                                  f"drop {stage.name!r}")
        for section in stage.sections:
            if not hasattr(config, section):
                raise ConfigError(f"stages: {stage.name!r} reads config section [{section}], which no recipe has")
    return chosen


def by_name(name: str) -> Stage:
    for stage in RECIPE:
        if stage.name == name:
            return stage
    raise KeyError(f"unknown stage {name!r}, expected one of {', '.join(stage_names())}")


def output_path(workdir: str | Path, stage: str, item: str, role: str) -> Path:
    """Where a finished item of `stage` keeps its `role` output (benches and tools use this, never a
    literal file name)."""
    return Workspace(workdir).item_dir(stage, item) / by_name(stage).outputs[role].name


def view(workdir: str | Path) -> WorkspaceView:
    """A workspace's finished items as its recipe plans them, planned once for as many questions as
    the caller asks of it (vtfset/runner/view.py)."""
    ws, config, videos, _ = load_workspace(workdir)
    return WorkspaceView(ws, recipe_stages(config), config, videos)


def finished(workdir: str | Path, stage: str) -> dict[str, Result]:
    """Every up-to-date finished item of `stage` in a workspace (not every folder on disk: a stale
    item, or one its source no longer yields, is left out), by item id. One question: a caller
    with several asks one `view`."""
    return view(workdir).finished(stage)


def finished_outputs(workdir: str | Path, stage: str, role: str) -> list[Path]:
    """The `role` files of every up-to-date finished item of `stage`, sorted by item id."""
    return view(workdir).outputs(stage, role)


def dataset_root(path: str | Path, require_index: bool = True) -> Path:
    """A dataset folder (its index.json), or a workspace whose stats stage finished one: every
    command that reads a dataset takes either. `require_index=False`: any other folder is passed
    on as it is (the trainer reads shard folders that have no index, and says so itself)."""
    root = Path(path)
    if Workspace(root).is_workspace():
        folders = finished_outputs(root, "stats", "index")
        if not folders:
            built = Workspace(root).item_dir("stats", DATASET) / INDEX
            if built.is_file():  # built once, and something before it changed since (a review decision)
                raise WorkspaceError(f"{root}: the dataset in {built.parent} is out of date: a stage before it "
                                     "changed since it was built (a review decision, the recipe, a video); rebuild "
                                     f"it with `vtfset run --workdir {root}` (what is still fresh is not redone)")
            raise WorkspaceError(f"{root}: the workspace has no finished dataset yet; run the pipeline through stats")
        return folders[0].parent
    if require_index and not (root / INDEX).is_file():
        raise WorkspaceError(f"{root}: no {INDEX} (expected a dataset folder, e.g. W/stats/dataset, or a workspace)")
    return root
