"""Small stages built on the real stage API, for testing the runner's mechanics quickly.

Each reads a different real config section, so changing one key must rerun exactly the stages that
read it and the ones after them. TOY_DELAY (seconds) slows every item down so a test can kill a run
while a stage is mid-way.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

from vtfset.recipe import PipelineConfig
from vtfset.manifest import Video
from vtfset.runner import (File, Interrupted, ItemError, LocalExecutor, PerClip, PerGroup, Stage, run_stages)
from vtfset.workspace import Workspace


SLOW_S = 0.3  # the pause of an item whose input says SLOW


def _pause(item=None) -> None:
    """TOY_DELAY slows every item of this process; an input that starts with SLOW slows its own
    items wherever they run (a Ray worker does not see the test's environment)."""
    delay = float(os.environ.get("TOY_DELAY", "0"))
    if item is not None and item.video is not None and Path(item.video.path).read_bytes().startswith(b"SLOW"):
        delay = max(delay, SLOW_S)
    time.sleep(delay)


def first(item, inputs, config, out: Path, budget) -> dict:
    _pause(item)
    content = Path(item.video.path).read_bytes()
    if content.startswith(b"KILL"):  # a native crash or the OOM killer, as the runner sees it
        os.kill(os.getpid(), signal.SIGKILL)
    if content.startswith(b"NAN"):
        (out / "first.txt").write_text("nan\n")
        return {"clips": [], "score": float("nan"), "zero": -0.0}
    if content.startswith(b"BAD"):
        raise ItemError("bad_input", f"{item.video.path}: toy input marked bad")
    (out / "first.txt").write_text(f"{item.id} scan={config.probe.scan_packets}\n")
    clips = 1 if content.startswith(b"ONE") else 2
    return {"clips": [{"id": f"{item.id}-c{i}", "n": i} for i in range(clips)]}


def second(item, inputs, config, out: Path, budget) -> dict:
    _pause(item)
    prev = inputs["first"].path("text").read_text()
    (out / "second.txt").write_text(prev + f"fps={config.media.fps}\n")
    return {"fps": config.media.fps}


def third(item, inputs, config, out: Path, budget) -> dict:
    _pause(item)
    prev = inputs["second"].path("text").read_text()
    (out / "third.txt").write_text(prev + f"{item.id} n={item.data['n']} weights={config.smooth.weights}\n")
    return {"n": item.data["n"]}


def per_subject(item, inputs, config, out: Path, budget) -> dict:
    """A group stage: one item per subject over the finished `third` clips."""
    texts = {clip: result.path("text").read_text() for clip, result in inputs["third"].items()}
    (out / "subject.txt").write_text("".join(texts[c] for c in sorted(texts)))
    return {"clips": sorted(texts), "videos": sorted(inputs["second"])}


def whole(item, inputs, config, out: Path, budget) -> dict:
    """A whole-dataset stage over the subjects."""
    counts = {subject: len(result.result["clips"]) for subject, result in inputs["subject"].items()}
    (out / "dataset.json").write_text(json.dumps(counts, sort_keys=True))
    return {"subjects": counts}


def text(name: str) -> dict:
    return {"text": File(name, "text/plain")}


STAGES = [
    Stage("first", "1", first, config=("probe",), outputs=text("first.txt")),
    Stage("second", "1", second, config=("media",), after=("first",), outputs=text("second.txt")),
    Stage("third", "1", third, config=("smooth",), after=("second",), items=PerClip("first", "clips"),
          outputs=text("third.txt")),
    Stage("subject", "1", per_subject, after=("third", "second"), items=PerGroup("third", by="subject"),
          outputs=text("subject.txt")),
    Stage("dataset", "1", whole, after=("subject",), items=PerGroup("subject", by="dataset"),
          outputs={"counts": File("dataset.json", "json")}),
]


def make_videos(folder: Path, n: int, bad: tuple[int, ...] = (), slow: bool = False) -> list[Video]:
    folder.mkdir(parents=True, exist_ok=True)
    videos = []
    for i in range(n):
        path = folder / f"v{i:02d}.bin"
        if not path.exists():  # rewriting would change the mtime, and so every fingerprint
            path.write_bytes(b"BAD" if i in bad else b"SLOW" if slow else b"ok")
        videos.append(Video(video_id=f"v{i:02d}", path=str(path), subject_id=f"s{i % 3}"))
    return videos


def run(workdir: Path, videos: list[Video], config: PipelineConfig | None = None, workers: int = 2,
        stages: list[Stage] | None = None) -> dict:
    ws = Workspace(workdir)
    with ws.lock(), LocalExecutor(workers) as ex:
        return run_stages(stages or STAGES, config or PipelineConfig(), videos, ws, ex, stream=sys.stderr)


if __name__ == "__main__":
    # python toystages.py WORKDIR INPUTS N WORKERS: the subprocess that the resume test kills.
    workdir, inputs, n, workers = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    try:
        print(json.dumps(run(workdir, make_videos(inputs, n), workers=workers)))
    except Interrupted:
        sys.exit(130)
