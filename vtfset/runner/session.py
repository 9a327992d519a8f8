"""One run over a workspace, as the command line, the demo and the benches all start it: lock the
workspace, record what it is run with, run the stages on an executor, release."""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from .. import __version__
from ..config import ConfigError, parse_config
from ..manifest import Video
from ..workspace import Workspace, WorkspaceError
from .executors import executor_kind
from .run import run_stages
from .stage import Stage

if TYPE_CHECKING:  # assembled from the stage registry, which imports the runner
    from ..config import PipelineConfig


def run_recipe(stages: list[Stage], config: PipelineConfig, videos: list[Video], workdir: str | Path,
               workers: int | None = None, until: str | None = None, stream=None,
               sources: dict | None = None, announce: Callable[[str], None] | None = None,
               claim: bool = True, executor: str = "local", address: str | None = None) -> dict:
    """Run `stages` over `videos` into `workdir` on the `executor` (a name of
    vtfset/runner/executors.py); returns run_stages' summary.
    `sources` (recipe and manifest file names) go into the workspace snapshot. `claim=False`: the
    caller checked the folder itself before putting its own input into it (the demo)."""
    ws = Workspace(workdir)
    if claim:
        ws.check_claimable()
    with ws.lock():
        ws.save_snapshot({"vtfset_version": __version__, "config": config.to_dict(), "updated": time.time(),
                          "until": until, **(sources or {})},
                         [v.to_dict() for v in videos])
        with executor_kind(executor).make(workers if workers is not None else config.runner.workers, address) as ex:
            if announce is not None:
                announce(f"{len(videos)} video(s), recipe {config.name!r}, {ex.describe()}, workspace {ws.root}")
            return run_stages(stages, config, videos, ws, ex, until=until, stream=stream)


def load_workspace(root: str | Path) -> tuple[Workspace, PipelineConfig, list[Video], dict]:
    """A workspace's snapshot: the config and manifest rows it was last run with."""
    ws = Workspace(root)
    snapshot, rows = ws.load_snapshot()
    try:
        config = parse_config(snapshot["config"], str(ws.snapshot_path))
    except ConfigError as e:
        # Usually a workspace last run by another vtfset version, whose recipe keys differ.
        made_by = snapshot.get("vtfset_version", "an unknown version")
        raise WorkspaceError(f"{e}; the workspace was last run by vtfset {made_by}: run `vtfset run` on it again "
                             "with your recipe") from None
    try:
        videos = [Video(**row) for row in rows]
    except TypeError as e:
        raise WorkspaceError(f"damaged workspace: {ws.manifest_path}: {e}") from None
    return ws, config, videos, snapshot
