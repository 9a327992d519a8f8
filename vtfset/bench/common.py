"""What every benchmark shares: the machine it ran on, medians of repeated timings, generated inputs,
and running the recipe's stages into a scratch workspace the way `vtfset run` does."""

from __future__ import annotations

import os
import platform
import shutil
import statistics
import sys
import time
from pathlib import Path

import av

from ..recipe import PipelineConfig, select
from ..manifest import Video
from ..runner import cores
from ..runner.session import run_recipe
from ..synth.astronaut import AstronautVideo, write_video
from ..synth.corpus import CorpusConfig
from ..workspace import Workspace


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    from ..encoder.precision import int8_features
    from .isa import describe

    int8 = ", ".join(int8_features()) or "no VNNI/AMX"
    return f"{cpu} ({describe()}; {int8}), {cores()} cores, Python {platform.python_version()}"


_STARTED: list[float] = []


def step(text: str) -> None:
    """A progress line on stderr (stdout keeps the figures, and --json stays parseable): a bench
    runs for minutes, and a silent one looks hung."""
    if not _STARTED:
        _STARTED.append(time.perf_counter())
    print(f"bench [{time.perf_counter() - _STARTED[0]:5.0f} s] {text}", file=sys.stderr, flush=True)


def median_rate(repeats: int, body, label: str | None = None) -> float:
    """Median frames/s of `body(frames)` over repeats (each announced when `label` names it)."""
    rates = []
    for r in range(repeats):
        if label:
            step(f"timing {label}, repeat {r + 1}/{repeats}")
        t0 = time.perf_counter()
        n = body()
        rates.append(n / (time.perf_counter() - t0))
    return statistics.median(rates)


MARKER = ".vtfset-bench"  # what makes a folder one the benches may clear parts of


class BenchFolderError(ValueError):
    """--workdir names a folder the benches did not make: they delete and rewrite inside theirs."""


def claim_folder(folder: Path) -> None:
    """The bench's --workdir: new, empty, or made by a bench before (its marker file). The benches
    delete and rebuild workspaces inside it, so any other folder is refused, untouched."""
    if folder.exists() and not (folder / MARKER).is_file() and (not folder.is_dir() or any(folder.iterdir())):
        raise BenchFolderError(f"--workdir {folder}: exists and was not made by vtfset bench (no {MARKER}); the "
                               "benches delete and rewrite workspaces inside it, so choose a new or empty folder")
    folder.mkdir(parents=True, exist_ok=True)
    (folder / MARKER).write_text("made by vtfset bench: its inputs and scratch workspaces\n")


def usable_video(path: Path) -> bool:
    """Whether a cached input video opens with a video stream and a duration: a cache cut short
    by a killed bench or a full disk is rebuilt, not measured."""
    if not path.is_file():
        return False
    try:
        with av.open(str(path)) as container:
            return bool(container.streams.video) and (container.duration or 0) > 0
    except (av.FFmpegError, OSError, ValueError):
        return False


def long_copy(short: Path, out: Path, times: int) -> Path:
    """The short video repeated `times` times by remuxing its packets (no re-encode, so it is fast)."""
    if usable_video(out):
        return out
    tmp = out.with_suffix(".tmp.mp4")
    with av.open(str(short)) as src:
        # A little more than the longest stream, so the copies' timestamps never overlap.
        duration = src.duration / av.time_base + 0.1
        with av.open(str(tmp), "w") as dst:
            streams = {s.index: dst.add_stream_from_template(s) for s in src.streams if s.type in ("video", "audio")}
            for k in range(times):
                src.seek(0)
                for packet in src.demux(*[src.streams[i] for i in streams]):
                    if packet.dts is None:
                        continue
                    shift = int(round(k * duration / packet.time_base))
                    packet.pts, packet.dts = packet.pts + shift, packet.dts + shift
                    packet.stream = streams[packet.stream.index]
                    dst.mux(packet)
    os.replace(tmp, out)
    return out


def bench_video(folder: Path, seconds: int) -> Path:
    path = folder / f"talk-{seconds}s-1280x720.mp4"
    if seconds > 60:
        return long_copy(bench_video(folder, 60), path, seconds // 60)
    if not usable_video(path):
        step(f"writing the {seconds} s test video {path.name}")
        write_video(path, AstronautVideo(seconds=seconds, size=(1280, 720), seed=7))
    return path


def bare_encoder_rates(encoder, batches: tuple[int, ...], repeats: int, frames: int = 64) -> dict[int, float]:
    """Frames/s of an encoder session alone (random images, no decode) at each batch size: the
    limit the encode stage is measured against."""
    import numpy as np

    from ..encoder.contract import INPUT_SIZE

    rates = {}
    for b in batches:
        x = np.random.default_rng(0).random((b, 3, INPUT_SIZE, INPUT_SIZE), dtype=np.float32)
        encoder(x)  # warm-up: the first run allocates
        steps = max(1, frames // b)

        def bare() -> int:
            for _ in range(steps):
                encoder(x)
            return steps * b

        rates[b] = median_rate(repeats, bare, f"the bare encoder at batch {b}")
    return rates


def run_workspace(config: PipelineConfig, videos: list[Video], workdir: Path, workers: int,
                  until: str | None = None) -> float:
    """Run the recipe's stages (up to `until`) into `workdir`, quietly; returns the wall seconds."""
    step(f"running {len(videos)} video(s) through the recipe{f' up to {until}' if until else ''} into {workdir}")
    with open(os.devnull, "w") as quiet:
        t0 = time.perf_counter()
        run_recipe(select(config), config, videos, workdir, workers, until=until, stream=quiet)
        return time.perf_counter() - t0


def encoder_pack(folder: Path, name: str, encoder: Path) -> Path:
    """A pack named `name` around `encoder`, with the bundled stand-in pack's other files (its detail
    decoder, head and Face Mesh embedding)."""
    from ..packs import load_pack, write_pack

    standin = load_pack("standin")
    pack = folder / f"pack-{name}"
    shutil.rmtree(pack, ignore_errors=True)
    pack.mkdir(parents=True)
    sources = {"encoder": (Path(encoder), "encoder.onnx")}
    sources |= {role: (path, path.name) for role, (path, _) in standin.files.items() if not role.startswith("encoder")}
    for src, name_in_pack in sources.values():
        # A DECA-sized encoder is 200 MB: a hard link, not a copy (a pack holds no symlinks out of it).
        try:
            os.link(src.resolve(), pack / name_in_pack)
        except OSError:  # another file system
            shutil.copy(src, pack / name_in_pack)
    write_pack(pack, "standin", name, "bench", {role: name_in_pack for role, (_, name_in_pack) in sources.items()})
    return pack


BENCH_CORPUS = CorpusConfig(subjects=3, utterances=2, seconds=(3.0, 4.0), seed=11)  # the accuracy and fit benches'
MEDIA_UNTIL = "mesh"  # the media stages: probe, track, crop and the dense landmarks


def run_media(video: Path, workdir: Path, workers: int, copies: int = 1) -> dict:
    """The media stages on `copies` videos (the same file under different ids) with `workers`."""
    videos = [Video(f"bench-{i}", str(video), f"bench-{i}") for i in range(copies)]
    shutil.rmtree(workdir, ignore_errors=True)  # a timing of finished work would measure nothing
    seconds = run_workspace(PipelineConfig(), videos, workdir, workers, until=MEDIA_UNTIL)
    ws = Workspace(workdir)
    frames = sum(ws.record("track", v.video_id)["result"]["frames"] for v in videos)
    return {"frames": frames, "seconds": seconds}
