"""`vtfset bench render`: how fast the render stage draws, on this machine.

- renders/s at 512: the overlay render (the stand-in head, SH-shaded, over a crop) and the detail
  render (subdivided, displaced) timed separately over `repeats` frames after one warm-up frame.
- seconds per clip at the default sampling: render_clip on a clip whose truth is known (bench/clip.py) of
  `clip_seconds`, with RenderConfig() defaults, end to end (arrays, metrics, decode, renders,
  images, sheet, plot).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from ..qa.config import RenderConfig
from ..qa.inputs import load_clip
from ..qa.metrics import crop_view
from ..qa.panels import PanelRenderer, RenderModel
from ..qa.render import render_clip
from .clip import KnownClip, write_known_clip
from .common import step


def bench_render(model: RenderModel | None = None, size: int = 512, repeats: int = 16, clip_seconds: float = 4.0,
                 config: RenderConfig | None = None) -> dict:
    """Measure; returns a JSON-able dict of the figures and what they were measured on."""
    if model is None:
        from vtfset.packs import load_pack

        model = RenderModel.from_pack(load_pack("standin"))
    config = config or RenderConfig()
    with tempfile.TemporaryDirectory(prefix="vtfset-bench-render-") as tmp:
        spec = KnownClip(frames=max(3, round(clip_seconds * 30)), size=size)
        files = write_known_clip(Path(tmp) / "clip", spec, clip_id="bench")
        arrays = load_clip(files)
        crop = np.zeros((size, size, 3), dtype=np.uint8)
        sm = arrays.smoothed
        timings = {"overlay": [], "detail": []}
        step(f"timing {repeats} overlay and detail renders at {size} px")
        with PanelRenderer(model, config.detail_subdivisions) as renderer:
            for k in range(repeats + 1):
                f = k % len(arrays)
                vertices = renderer.posed(sm, f)
                view = crop_view(sm["cam"][f], arrays.crop224_from_crop, size)
                t0 = time.perf_counter()
                renderer.overlay(crop, vertices, sm["tex"][f], sm["light"][f], view, config.overlay_alpha)
                t1 = time.perf_counter()
                renderer.detail(vertices, renderer.displacement(sm, f), sm["light"][f], view,
                                config.detail_albedo, config.detail_gain)
                t2 = time.perf_counter()
                if k:  # the first frame pays for the GL context
                    timings["overlay"].append(t1 - t0)
                    timings["detail"].append(t2 - t1)
        step(f"rendering a {clip_seconds:g} s clip's QA outputs")
        t0 = time.perf_counter()
        record = render_clip(files, model, config, Path(tmp) / "out", crop_size=size)
        clip_s = time.perf_counter() - t0
    overlay, detail = (float(np.median(timings[k])) for k in ("overlay", "detail"))
    return {
        "size": size, "repeats": repeats, "head": model.head.name,
        "overlay_renders_per_s": round(1 / overlay, 2), "detail_renders_per_s": round(1 / detail, 2),
        "frames_per_s": round(1 / (overlay + detail), 2),
        "clip_seconds": round(len(arrays) / 30, 2), "clip_frames": len(arrays),
        "sampled_frames": len(record["sampled"]), "seconds_per_clip": round(clip_s, 2),
        "sample_frames": config.sample_frames, "worst_frames": config.worst_frames,
    }


def render_text(result: dict) -> str:
    return (f"renders at {result['size']}: overlay {result['overlay_renders_per_s']}/s, detail "
            f"{result['detail_renders_per_s']}/s ({result['frames_per_s']} sampled frames/s); render stage: "
            f"{result['seconds_per_clip']} s per {result['clip_seconds']} s clip at the default sampling "
            f"({result['sampled_frames']} frames)")
