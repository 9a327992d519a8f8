"""The toy stages as the Ray tests run them, in a module of their own: Ray's workers import the
stage functions by name, and this module imports nothing heavy (the test module imports the whole
recipe, which would cost every fresh worker seconds).

The second stage is declared a GPU stage, so the Ray executor runs it on its actor pool (on a
cluster without GPUs the actors ask for CPUs), and the first wants two threads.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
from pathlib import Path

import toystages
from vtfset.recipe import PipelineConfig
from vtfset.runner import Resources, run_stages
from vtfset.workspace import Workspace


def toy_stages(first=toystages.first, second=toystages.second):
    stages = list(toystages.STAGES)
    stages[0] = dataclasses.replace(stages[0], run=first, resources=Resources(threads=2, memory_mb=256))
    stages[1] = dataclasses.replace(stages[1], run=second, resources=Resources(threads=1, memory_mb=256, gpu=True))
    return stages


def _kill_once(item, stage: str) -> None:
    """SIGKILL this worker the first time `stage` runs an item the test marked (the mark is renamed
    to say it happened; a file, since Ray's workers started before the test could set a variable)."""
    mark = Path(item.video.path).parent / f"kill-{stage}-{item.id}"
    if mark.exists():
        mark.rename(mark.with_name(f"killed-{stage}-{item.id}"))
        os.kill(os.getpid(), signal.SIGKILL)


def first_killed_once(item, inputs, config, out, budget):
    _kill_once(item, "first")
    return toystages.first(item, inputs, config, out, budget)


def second_killed_once(item, inputs, config, out, budget):
    _kill_once(item, "second")
    return toystages.second(item, inputs, config, out, budget)


def run_toys(workdir: Path, videos, executor, stages=None) -> dict:
    ws = Workspace(workdir)
    with ws.lock(), executor as ex:
        return run_stages(stages or toy_stages(), PipelineConfig(), videos, ws, ex, stream=sys.stderr)
