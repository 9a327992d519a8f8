"""One run over a workspace, as the command line, the demo and the benches all start it: lock the
workspace, record what it is run with, run the stages on an executor, release."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable

from .. import __version__
from ..manifest import Video
from ..workspace import Workspace
from .executors import executor_kind
from .run import run_stages
from .stage import Stage


def run_recipe(stages: list[Stage], config: Any, videos: list[Video], workdir: str | Path,
               workers: int | None = None, until: str | None = None, stream=None,
               sources: dict | None = None, announce: Callable[[str], None] | None = None,
               claim: bool = True, executor: str = "local", address: str | None = None) -> dict:
    """Run `stages` over `videos` into `workdir` on the `executor` (a name of
    vtfset/runner/executors.py); returns run_stages' summary. `stages` and `config` are a recipe's
    (vtfset.recipe.Recipe), which a workspace's snapshot records.
    `sources` (recipe and manifest file names) go into the workspace snapshot. `claim=False`: the
    caller checked the folder itself before putting its own input into it (the demo)."""
    ws = Workspace(workdir)
    if claim:
        ws.check_claimable()
    with ws.lock():
        ws.check_confined([s.name for s in stages])
        ws.save_snapshot({"vtfset_version": __version__, "config": config.to_dict(), "updated": time.time(),
                          "until": until, **(sources or {})},
                         [v.to_dict() for v in videos])
        with executor_kind(executor).make(workers if workers is not None else config.runner.workers, address) as ex:
            if announce is not None:
                announce(f"{len(videos)} video(s), recipe {config.name!r}, {ex.describe()}, workspace {ws.root}")
            return run_stages(stages, config, videos, ws, ex, until=until, stream=stream)
