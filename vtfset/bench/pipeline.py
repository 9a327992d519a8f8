"""`vtfset bench pipeline`: the whole recipe as a user runs it, against the bare limits of its parts.

A generated corpus of 720p 30 fps talking videos (the astronaut photograph moving and talking, one
subject per video so the split has subjects to share out) goes through every stage of the recipe
on the local executor with one worker per core. In the same run the bare parts are timed alone:
the encoder session at its best batch, decoding a 720p video, and RetinaFace at the recipe's
detection size (per source frame, as the detector runs on every `detect_stride`-th one). Reported:
source frames/s end to end and the real-time factor, each stage's wall seconds and its own rate
(frames over its busy seconds, and per worker: W/<stage>/_stats.json), CPU utilisation, peak memory, the efficiency (end-to-end frames/s over the bare encoder's), and
the hours 3D-VTFSET's 20.8 h of video would take here.
"""

from __future__ import annotations

import dataclasses
import resource
import time
from pathlib import Path

from ..recipe import PipelineConfig, Recipe, finished, finished_outputs, select
from ..encoder.config import EncodeConfig
from ..encoder.contract import Encoder
from ..face.retinaface import RetinaFace
from ..manifest import Video
from ..media.decode import frames_at_rate, to_rgb, video_origin
from ..runner import cores, last_run_stats
from ..synth.astronaut import AstronautVideo, write_video
from ..workspace import Workspace
from .common import bare_encoder_rates, encoder_pack, machine, median_rate, run_workspace, step, usable_video

PAPER_HOURS = 20.8  # 3D-VTFSET: 2.25 M frames at 30 fps
ENCODERS = ("standin", "deca-sized")
PRECISIONS = ("fp32", "int8", "fp16")


def corpus(folder: Path, videos: int, seconds: float) -> list[Video]:
    folder.mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(videos):
        path = folder / f"talk-{i}-{seconds:g}s-1280x720.mp4"
        if not usable_video(path):
            write_video(path, AstronautVideo(seconds=seconds, size=(1280, 720), seed=20 + i, tone_hz=150.0 + 30 * i))
        rows.append(Video(f"bench-{i}", str(path), f"subject-{i}"))
    return rows


def _encoder_model(folder: Path, encoder: str) -> Path:
    from ..encoder.deca_export import export_random_deca_encoder
    from ..packs import load_pack

    if encoder == "standin":
        return load_pack("standin").path("encoder")
    model = folder / "deca_sized_random.onnx"
    if not model.is_file():
        export_random_deca_encoder(model)
    return model


def bare_encoder_fps(model: Path, repeats: int, batches=(8, 16, 32, 64), half: bool = False) -> tuple[float, int]:
    """The bare session's frames/s at its best batch, and that batch."""
    rates = bare_encoder_rates(Encoder.load(model, threads=cores(), half=half), batches, repeats, frames=128)
    best = max(rates, key=rates.get)
    return rates[best], best


def bare_media_fps(video: Path, config: PipelineConfig, repeats: int) -> dict:
    origin = video_origin(video)
    stop = 150

    def decode() -> int:
        n = 0
        for gf in frames_at_rate(video, config.media.fps, origin, 0, stop):
            to_rgb(gf.frame)
            n += 1
        return n

    small = [to_rgb(gf.frame, config.track.detect_max_side)[0] for gf in frames_at_rate(video, 30.0, origin, 0, 10)]
    detector = RetinaFace(config.track.detect_score, config.track.nms_iou, threads=cores())

    def detect() -> int:
        for image in small:
            detector.detect(image)
        return len(small) * config.track.detect_stride

    return {"decode_fps": round(median_rate(repeats, decode), 1),
            "detect_fps_per_source_frame": round(median_rate(repeats, detect), 1)}


def bench_pipeline(folder: Path, encoder: str = "standin", precision: str = "fp32", videos: int = 4,
                   seconds: float = 45.0, repeats: int = 3) -> dict:
    if encoder not in ENCODERS or precision not in PRECISIONS:
        raise ValueError(f"encoder {encoder!r}, precision {precision!r}: expected one of {ENCODERS} and {PRECISIONS}")
    rows = corpus(folder / "corpus", videos, seconds)
    model = _encoder_model(folder, encoder)
    pack = encoder_pack(folder, f"pipeline-{encoder}", model)
    base = Recipe.named("demo").config
    session_precision = "fp16" if precision == "fp16" else "fp32"  # int8 is quantised below, from fp32 crops
    config = dataclasses.replace(base, encode=EncodeConfig(pack=str(pack), precision=session_precision))
    if precision == "int8":
        from ..encoder.quantize import quantize_pack

        calibration = folder / "calibration"
        run_workspace(config, rows[:1], calibration, cores(), until="crop")
        quantize_pack(pack, finished_outputs(calibration, "crop", "video"), frames=128)
        config = dataclasses.replace(config, encode=EncodeConfig(pack=str(pack), precision="int8"))

    work = folder / f"work-{encoder}-{precision}-{int(time.time())}"
    before = resource.getrusage(resource.RUSAGE_CHILDREN), resource.getrusage(resource.RUSAGE_SELF)
    wall = run_workspace(config, rows, work, cores())
    after = resource.getrusage(resource.RUSAGE_CHILDREN), resource.getrusage(resource.RUSAGE_SELF)
    cpu = sum(a.ru_utime + a.ru_stime - b.ru_utime - b.ru_stime for a, b in zip(after, before))
    frames = sum(r.result["frames"] for r in finished(work, "track").values())
    stats = {s.name: last_run_stats(Workspace(work), s.name) for s in select(config)}
    stats = {name: figures for name, figures in stats.items() if figures}

    step("timing the bare limits: encoder, decode, detection")
    limit_fps, best_batch = bare_encoder_fps(pack_model(pack, precision), repeats, half=precision == "fp16")
    e2e_fps = frames / wall
    return {
        "machine": machine(), "date": time.strftime("%Y-%m-%d"), "encoder": encoder, "precision": precision,
        "input": f"{videos} x {seconds:g} s 1280x720 30 fps H.264 talking videos (astronaut), one subject each",
        "source_frames": frames, "wall_s": round(wall, 1), "end_to_end_fps": round(e2e_fps, 1),
        "real_time_factor": round(e2e_fps / 30.0, 2),
        "stage_wall_s": {stage: figures["wall_s"] for stage, figures in stats.items()},
        "stage_frames_per_s": {stage: {"busy": figures.get("frames_per_s"),
                                       "per_worker": figures.get("frames_per_worker_s")}
                               for stage, figures in stats.items() if figures.get("frames_per_s")},
        "encoder_busy_share": stats["encode"]["busy_share"],
        "cpu_utilisation": round(cpu / (wall * cores()), 3), "cores": cores(),
        "peak_memory_mb": {"worker_max": round(after[0].ru_maxrss / 1024, 1), "runner": round(after[1].ru_maxrss / 1024, 1)},
        "bare": {"encoder_fps": round(limit_fps, 1), "encoder_best_batch": best_batch,
                 **bare_media_fps(Path(rows[0].path), config, repeats)},
        "efficiency": round(e2e_fps / limit_fps, 3),
        "projected_hours_for_20_8h": round(PAPER_HOURS * 30 * 3600 / e2e_fps / 3600, 1),
        "clips": len(finished(work, "crop")), "workspace": str(work),
    }


def pack_model(pack: Path, precision: str) -> Path:
    from ..packs import load_pack

    return load_pack(pack).path("encoder_int8" if precision == "int8" else "encoder")


def pipeline_text(r: dict) -> str:
    stages = ", ".join(f"{k} {v}" for k, v in r["stage_wall_s"].items())
    rates = ", ".join(f"{k} {v['busy']} ({v['per_worker']} a worker)" for k, v in r["stage_frames_per_s"].items())
    return "\n".join([
        f"machine: {r['machine']} ({r['date']}); {r['input']}; encoder {r['encoder']} {r['precision']}",
        f"end to end: {r['source_frames']} source frames in {r['wall_s']} s = {r['end_to_end_fps']} frames/s "
        f"({r['real_time_factor']}x real time), CPU {100 * r['cpu_utilisation']:.0f}% of {r['cores']} cores",
        f"stages (wall s, first start to last end; streamed stages overlap): {stages}",
        f"stage rates (frames/s of each stage's own busy time): {rates}",
        f"encoder busy {100 * r['encoder_busy_share']:.0f}% of the wall time",
        f"bare: encoder {r['bare']['encoder_fps']} frames/s (batch {r['bare']['encoder_best_batch']}), decode "
        f"{r['bare']['decode_fps']}, detection {r['bare']['detect_fps_per_source_frame']} per source frame",
        f"efficiency (end to end / bare encoder): {r['efficiency']}; 20.8 h of video: {r['projected_hours_for_20_8h']} h",
        f"peak memory (MB): {r['peak_memory_mb']}",
    ])
