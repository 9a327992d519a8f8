"""A recipe: every setting of one run (`PipelineConfig`: config.py's shared sections and each stage's
own) and the stages it runs, chosen from the registry and checked before any work; and a workspace
as the queries see it, planned with the recipe it was last run with.

This module sits above the stages (it reads their declarations) and below the commands; nothing
under it imports it, so the stage registry, the runner and the config sections import in any order.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .config import ConfigError, assemble, build, markdown_reference as config_table, read_toml, resolve_paths
from .dataset.shards import INDEX
from .manifest import Video
from .runner import DATASET, Result, Stage, WorkspaceView
from .stages import RECIPE, by_name, stage_names
from .workspace import Workspace, WorkspaceError

# The recipe's config: config.py's sections, then each stage's own in registry order.
PipelineConfig = assemble(tuple((s.name, s.settings) for s in RECIPE if s.settings is not None), __name__)

_HERE = Path(__file__).resolve().parent
SHIPPED = (_HERE / "pipelines", _HERE.parent / "pipelines")  # inside the wheel, or beside the source tree


def markdown_reference() -> str:
    """docs/configuration.md's table of every key of a recipe (a test keeps the two identical)."""
    return config_table(PipelineConfig)


def recipe_path(name: str) -> Path:
    """A shipped recipe's file (pipelines/NAME.toml)."""
    for folder in SHIPPED:
        path = folder / f"{name}.toml"
        if path.is_file():
            return path
    raise FileNotFoundError(f"recipe {name!r} not found in {', '.join(map(str, SHIPPED))}")


def shipped_names() -> list[str]:
    return sorted({p.stem for folder in SHIPPED if folder.is_dir() for p in folder.glob("*.toml")
                   if not p.stem.startswith("train-")})


def recipe_file(name_or_path: str | Path) -> Path:
    """`--pipeline`'s value: a recipe file, or the name of a shipped one (`--pipeline real`)."""
    path = Path(name_or_path)
    if path.is_file() or path.suffix == ".toml" or len(path.parts) > 1:
        return path
    try:
        return recipe_path(str(name_or_path))
    except FileNotFoundError:
        raise ConfigError(f"--pipeline {name_or_path}: neither a recipe file nor a shipped recipe (expected a "
                          f".toml file or one of {', '.join(shipped_names())})") from None


def select(config: Any) -> list[Stage]:
    """The stages a config runs, in the registry's order: all, or those its `stages` key names.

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


@dataclass(frozen=True)
class Recipe:
    """One recipe: its settings and the stages it runs (checked when made)."""

    config: Any  # a PipelineConfig
    stages: tuple[Stage, ...]

    @classmethod
    def of(cls, config: Any) -> Recipe:
        return cls(config, tuple(select(config)))

    @classmethod
    def parse(cls, table: dict, source: str = "<config>") -> Recipe:
        """A recipe from a TOML table (a recipe file's, or the one a workspace recorded)."""
        return cls.of(parse_config(table, source))

    @classmethod
    def load(cls, path: str | Path) -> Recipe:
        return cls.of(load_config(path))

    @classmethod
    def named(cls, name: str) -> Recipe:
        """A shipped recipe (pipelines/NAME.toml)."""
        return cls.load(recipe_path(name))

    @property
    def name(self) -> str:
        return self.config.name


def parse_config(table: dict, source: str = "<config>") -> Any:
    """A PipelineConfig from a table; relative paths stay as written (see load_config)."""
    return build(PipelineConfig, table, f"{source}: ")


def load_config(path: str | Path) -> Any:
    """A recipe file's PipelineConfig, its relative paths made absolute against the file's folder."""
    path = Path(path)
    return resolve_paths(parse_config(read_toml(path), str(path)), path.resolve().parent)


def load_workspace(root: str | Path) -> tuple[Workspace, Recipe, list[Video], dict]:
    """A workspace's snapshot: the recipe and manifest rows it was last run with."""
    ws = Workspace(root)
    snapshot, rows = ws.load_snapshot()
    try:
        recipe = Recipe.parse(snapshot["config"], str(ws.snapshot_path))
    except ConfigError as e:
        # Usually a workspace last run by another vtfset version, whose recipe keys differ.
        made_by = snapshot.get("vtfset_version", "an unknown version")
        raise WorkspaceError(f"{e}; the workspace was last run by vtfset {made_by}: run `vtfset run` on it again "
                             "with your recipe") from None
    try:
        videos = [build(Video, row if isinstance(row, dict) else {"row": row}, f"{ws.manifest_path}:{line}: ")
                  for line, row in enumerate(rows, 1)]
    except ConfigError as e:
        raise WorkspaceError(f"damaged workspace: {e}") from None
    return ws, recipe, videos, snapshot


def workspace_view(root: str | Path) -> WorkspaceView:
    """A workspace's up-to-date finished items as its recipe plans them, planned once for as many
    questions as the caller asks of it (vtfset/runner/view.py)."""
    ws, recipe, videos, _ = load_workspace(root)
    return WorkspaceView(ws, list(recipe.stages), recipe.config, videos)


def finished(workdir: str | Path, stage: str) -> dict[str, Result]:
    """One question's shorthand: `workspace_view(workdir).finished(stage)` (a caller with several
    asks one view)."""
    return workspace_view(workdir).finished(stage)


def finished_outputs(workdir: str | Path, stage: str, role: str) -> list[Path]:
    """One question's shorthand: `workspace_view(workdir).outputs(stage, role)`."""
    return workspace_view(workdir).outputs(stage, role)


def output_path(workdir: str | Path, stage: str, item: str, role: str) -> Path:
    """Where a finished item of `stage` keeps its `role` output (benches and tools use this, never a
    literal file name)."""
    return Workspace(workdir).item_dir(stage, item) / by_name(stage).outputs[role].name


def dataset_root(path: str | Path, require_index: bool = True) -> Path:
    """A dataset folder (its index.json), or a workspace whose stats stage finished one: every
    command that reads a dataset takes either. `require_index=False`: any other folder is passed
    on as it is (the trainer reads shard folders that have no index, and says so itself)."""
    root = Path(path)
    if Workspace(root).is_workspace():
        folders = workspace_view(root).outputs("stats", "index")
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
