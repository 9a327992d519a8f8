"""`vtfset bench media`: the media stages (probe, track, crop, mesh) end to end, their parts, and their
peak memory on a 60 s and a long video (memory must be bounded by the item, not the video)."""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
from pathlib import Path

import numpy as np

from ..recipe import PipelineConfig
from ..face.retinaface import RetinaFace
from ..media.decode import frames_at_rate, to_rgb, video_origin
from ..media.encode import VideoWriter
from ..media.warp import warp as warp_frame
from ..runner import cores
from .common import bench_video, machine, median_rate, run_media, step


def _parts(video: Path, repeats: int) -> dict:
    cfg = PipelineConfig()
    origin = video_origin(video)
    stop = 300  # 10 s of frames is enough for per-part rates

    def decode() -> int:
        n = 0
        for gf in frames_at_rate(video, 30.0, origin, 0, stop):
            to_rgb(gf.frame)
            n += 1
        return n

    small = [to_rgb(gf.frame, cfg.track.detect_max_side)[0] for gf in frames_at_rate(video, 30.0, origin, 0, 20)]
    full = [to_rgb(gf.frame)[0] for gf in frames_at_rate(video, 30.0, origin, 0, 20)]
    detector = RetinaFace(cfg.track.detect_score, cfg.track.nms_iou, threads=cores())

    def detect() -> int:
        for img in small:
            detector.detect(img)
        return len(small) * cfg.track.detect_stride  # each detection serves `stride` frames

    m = np.array([[0.9, 0, -300], [0, 0.9, -50], [0, 0, 1]], np.float64)

    def warp() -> int:
        for _ in range(5):
            for img in full:
                warp_frame(img, m, cfg.media.crop_size, cfg.crop.interpolation)
        return 5 * len(full)

    crops = [warp_frame(img, m, cfg.media.crop_size, cfg.crop.interpolation) for img in full]

    def encode() -> int:
        size = cfg.media.crop_size
        with VideoWriter(os.devnull, size, size, cfg.media.fps, crf=cfg.crop.crf, preset=cfg.crop.preset,
                         format="mp4") as out:
            for _ in range(3):
                for img in crops:
                    out.write(img)
        return 3 * len(crops)

    return {name: round(median_rate(repeats, fn), 1) for name, fn in
            (("decode", decode), ("detect", detect), ("warp", warp), ("encode", encode))}


def _peak_memory_mb(video: Path, workdir: Path) -> float:
    """Peak RSS of a fresh process running probe, track and crop in-process on one video."""
    code = ("import sys; from pathlib import Path; from vtfset.bench.common import run_media; "
            "run_media(Path(sys.argv[1]), Path(sys.argv[2]), 1); import resource; "
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
    out = subprocess.run([sys.executable, "-c", code, str(video), str(workdir)], check=True, capture_output=True,
                         text=True)
    return int(out.stdout.strip().splitlines()[-1]) / 1024


def bench_media(folder: Path, repeats: int = 3, long_seconds: int = 600, short_seconds: int = 60) -> dict:
    folder.mkdir(parents=True, exist_ok=True)
    short, long = bench_video(folder, short_seconds), bench_video(folder, long_seconds)
    e2e, e2e_one = [], []
    workers = cores()
    for r in range(repeats):
        # A corpus has many videos: one per worker shows what the machine does when all cores work.
        res = run_media(short, folder / f"work-{r}", workers, copies=workers)
        e2e.append(res["frames"] / res["seconds"])
        res = run_media(short, folder / f"work1-{r}", 1)
        e2e_one.append(res["frames"] / res["seconds"])
    step("timing the media parts alone")
    parts = _parts(short, repeats)
    step("measuring peak memory on the short and the long video")
    mem_short = _peak_memory_mb(short, folder / "mem-short")
    mem_long = _peak_memory_mb(long, folder / "mem-long")
    return {
        "machine": machine(), "input": f"{short_seconds} s 1280x720 30 fps H.264 talking face (astronaut)",
        "repeats": repeats,
        "media_fps": round(statistics.median(e2e), 1), "workers": workers, "videos_in_parallel": workers,
        "media_fps_one_process": round(statistics.median(e2e_one), 1), "stages": "probe, track, crop, mesh",
        "parts_fps": parts,
        "peak_memory_mb": {f"{short_seconds}s": round(mem_short, 1), f"{long_seconds}s": round(mem_long, 1),
                           "ratio": round(mem_long / mem_short, 3)},
        "targets": {"media_fps": ">= 60 (100 by the throughput issue)", "peak_memory_ratio": "<= 1.2"},
    }


def media_text(result: dict) -> str:
    mem = result["peak_memory_mb"]
    return "\n".join([
        f"machine: {result['machine']}",
        f"media stages ({result['stages']}) end to end: {result['media_fps']} frames/s with {result['workers']} "
        f"workers on {result['workers']} videos, {result['media_fps_one_process']} frames/s for one video in one "
        "process (target >= 60)",
        "parts (frames/s): " + ", ".join(f"{k} {v}" for k, v in result["parts_fps"].items()),
        f"peak memory: {mem} (target ratio <= 1.2)",
    ])
