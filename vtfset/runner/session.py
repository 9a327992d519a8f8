"""One run over a workspace, as the command line, the demo and the benches all start it: lock the
workspace, record what it is run with, run the stages on an executor, release."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

from .. import __version__
from ..config import ConfigError, PipelineConfig, parse_config
from ..manifest import Video
from ..workspace import Workspace, WorkspaceError
from .local import LocalExecutor
from .run import run_stages
from .stage import Stage


def run_recipe(stages: list[Stage], config: PipelineConfig, videos: list[Video], workdir: str | Path,
               workers: int | None = None, until: str | None = None, stream=None,
               sources: dict | None = None, announce: Callable[[str], None] | None = None) -> dict:
    """Run `stages` over `videos` into `workdir` on the local executor; returns run_stages' summary.
    `sources` (recipe and manifest file names) go into the workspace snapshot."""
    ws = Workspace(workdir)
    ws.check_claimable()
    with ws.lock():
        ws.save_snapshot({"vtfset_version": __version__, "config": config.to_dict(), "updated": time.time(),
                          "until": until, **(sources or {})},
                         [v.to_dict() for v in videos])
        with LocalExecutor(workers if workers is not None else config.runner.workers) as executor:
            if announce is not None:
                announce(f"{len(videos)} video(s), recipe {config.name!r}, {executor.workers} worker(s), "
                         f"workspace {ws.root}")
            return run_stages(stages, config, videos, ws, executor, until=until, stream=stream)


def load_workspace(root: str | Path) -> tuple[Workspace, PipelineConfig, list[Video], dict]:
    """A workspace's snapshot: the config and manifest rows it was last run with."""
    ws = Workspace(root)
    snapshot, rows = ws.load_snapshot()
    try:
        config = parse_config(snapshot["config"], str(ws.snapshot_path))
        videos = [Video(**row) for row in rows]
    except (ConfigError, TypeError) as e:
        raise WorkspaceError(f"damaged workspace: {ws.snapshot_path} or {ws.manifest_path}: {e}") from None
    return ws, config, videos, snapshot
