"""`vtfset bench encoder`: the bare ONNX session at its best batch (the limit), the encode stage end to
end, and a naive one-frame-at-a-time loop, for the stand-in encoder and a DECA-sized model (random
weights), in fp32 and int8."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np

from ..recipe import PipelineConfig, finished, finished_outputs
from ..encoder.config import EncodeConfig
from ..encoder.contract import Encoder
from ..encoder.frames import frames_224
from ..manifest import Video
from ..runner import Budget, ConfigView, Item, Result, cores
from ..stages import encode
from ..synth.astronaut import AstronautVideo, write_video
from .common import bare_encoder_rates, encoder_pack, machine, median_rate, run_media, step, usable_video


def _encode_figures(name: str, model: Path, crop: Result, folder: Path, repeats: int,
                    batches=(1, 4, 8, 16, 32)) -> dict:
    threads = cores()
    encoder = Encoder.load(model, threads=threads)
    limit = bare_encoder_rates(encoder, batches, repeats)
    best = max(limit, key=limit.get)

    pack = encoder_pack(folder, name, model)
    config = ConfigView(PipelineConfig(encode=EncodeConfig(pack=str(pack), batch_size=best, threads=threads)),
                        encode.STAGE.sections)
    inputs = {"crop": crop}

    def stage() -> int:
        out = folder / "encode-out"
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir()
        item = Item("bench", Video("bench", "", "bench"))
        return encode.STAGE.run(item, inputs, config, out, Budget(threads=threads))["frames"]

    stage()  # warm-up: the session is created once per worker in real runs too

    def naive() -> int:
        n = 0
        for image in frames_224(crop.path("video")):
            encoder(image[None].astype(np.float32) / 255.0)
            n += 1
        return n

    stage_fps, naive_fps = median_rate(repeats, stage, f"the encode stage ({name})"), median_rate(
        repeats, naive, f"one frame at a time ({name})")
    return {"limit_fps_by_batch": {str(k): round(v, 1) for k, v in limit.items()}, "best_batch": best,
            "limit_fps": round(limit[best], 1), "stage_fps": round(stage_fps, 1), "naive_fps": round(naive_fps, 1),
            "stage_over_limit": round(stage_fps / limit[best], 3), "threads": threads}


def bench_encoder(folder: Path, repeats: int = 3, deca_sized: bool = True) -> dict:
    """Bare session at its best batch (the limit), the encode stage end to end, and a naive
    one-frame-at-a-time loop, for the stand-in encoder and a DECA-sized model (random weights)."""
    from ..encoder.deca_export import export_random_deca_encoder
    from ..packs import PackError, load_pack
    from ..encoder.quantize import quantize_pack

    folder.mkdir(parents=True, exist_ok=True)
    video = folder / "talk-4s-1280x720.mp4"
    if not usable_video(video):
        write_video(video, AstronautVideo(seconds=4.0, size=(1280, 720), seed=3))
    work = folder / "encoder-crops"
    if not work.exists():
        run_media(video, work, 1)
    crops = finished(work, "crop")
    crop = crops[min(crops)]

    models: dict[str, Path] = {}
    try:
        models["standin"] = load_pack("standin").path("encoder")
    except PackError as e:
        print(f"bench encoder: no stand-in encoder ({e})", file=sys.stderr)
    if deca_sized:
        deca = folder / "deca_sized_random.onnx"
        if not deca.is_file():
            step("exporting a DECA-sized encoder with random weights")
            export_random_deca_encoder(deca)
        models["deca_sized"] = deca
    result = {"machine": machine(), "clip_frames": crop.result["frames"], "repeats": repeats, "models": {}}
    for name, model in models.items():
        fp32 = _encode_figures(f"{name}-fp32", model, crop, folder, repeats)
        step(f"quantising the {name} encoder to int8")
        int8_path = quantize_pack(encoder_pack(folder, f"{name}-quantise", model),
                                  finished_outputs(work, "crop", "video"), frames=64)
        int8 = _encode_figures(f"{name}-int8", int8_path, crop, folder, repeats,
                               batches=(fp32["best_batch"],))
        result["models"][name] = {"fp32": fp32, "int8": int8,
                                  "int8_speedup": round(int8["limit_fps"] / fp32["limit_fps"], 2)}
    result["targets"] = {"stage_over_limit": ">= 0.85", "int8_speedup": ">= 2"}
    return result


def encoder_text(result: dict) -> str:
    lines = [f"machine: {result['machine']}, clip of {result['clip_frames']} frames, median of {result['repeats']}"]
    for name, r in result["models"].items():
        for precision in ("fp32", "int8"):
            f = r[precision]
            lines.append(f"{name} {precision}: limit {f['limit_fps']} frames/s (batch {f['best_batch']}), stage "
                         f"{f['stage_fps']} ({f['stage_over_limit']:.2f} of the limit), naive {f['naive_fps']}")
        lines.append(f"{name}: int8 / fp32 limit = {r['int8_speedup']}x")
    return "\n".join(lines)


