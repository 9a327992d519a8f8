"""The render stage: each clip's fitted head drawn back over its crops, for a human to judge.

The paper re-renders every sequence to check its quality. Per clip: the head model of the clip's
pack, posed by the smoothed coefficients, projected with its DECA camera into the 512 crop, shaded
with its SH light and albedo and blended over the crop, beside a detail render; on sampled frames
(evenly spaced, plus the worst by the QA metrics), laid out on a contact sheet; a trajectory plot
of head rotation and jaw, raw against smoothed, over the audio envelope; QA metrics, flags and one
suspicion score in the record. The drawing is in vtfset/qa/ (render.py, panels.py, metrics.py).
The mesh stage's audio-visual sync and the agree stage's encoder agreement join the record: their
figures among the metrics (so `vtfset qa` shows them), their flags among the clip's flags.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import TypedDict

import numpy as np

from ..qa.config import RENDER_FLAGS, RenderConfig
from ..qa.files import FRAMES_DIR, METRICS, PLOT, SHEET, VIDEO
from ..qa.inputs import ClipFiles, ClipInputError
from ..qa.upstream import upstream_flags, upstream_metrics
from ..runner import DIR, Budget, ConfigView, File, Item, ItemError, Resources, Result, Stage
from . import track

VERSION = "7"  # 7: the figures left unmeasured and what ranked the WORST frames (none when nothing did); 6: the picture checks (blur, frozen, shake, second face); 5: the fit's residual and flags; 2: sync and encoder agreement in the record; 3: no wall time in qa.json; 4: their flags on the sheet
OUTPUTS = {
    "sheet": File(f"{SHEET}.png", "image/png", required=False),
    "sheet_jpeg": File(f"{SHEET}.jpg", "image/jpeg", required=False),  # render.image_format = "jpeg"
    "plot": File(PLOT, "image/png"),
    "metrics": File(METRICS, "json"),
    "frames": File(FRAMES_DIR, DIR, required=False),  # each sampled frame's panels at crop size
    "video": File(VIDEO, "video/mp4", required=False),  # render.full_video
}


class RenderResult(TypedDict):
    """What review, the review page and the QA commands read of a clip's record."""
    flags: list  # the QA flags and every stage's before it
    suspicion: float | None
    subject: str | None
    sheet: str  # file names in the item's folder, as the clips index names them
    plot: str
    metrics: dict
    sampled: list


@lru_cache(maxsize=2)
def _renderer(pack: str, threads: int, subdivisions: int):
    """The pack's head model, detail decoder and a renderer of them (a PanelRenderer), made once per
    worker process and kept for every clip it renders (never closed: the process's exit frees the
    GL context). pyrender and EGL load here, in the workers, not wherever the stage is declared."""
    from ..packs import load_pack
    from ..qa.panels import PanelRenderer, RenderModel

    return PanelRenderer(RenderModel.from_pack(load_pack(pack, verify=False), threads=threads), subdivisions)


def run(item: Item, inputs: dict[str, Result], config: ConfigView, out: Path, budget: Budget) -> dict:
    crop, encoded, smoothed, tracks = inputs["crop"], inputs["encode"], inputs["smooth"], inputs["track"]
    files = ClipFiles(item.id, crop.path("video"), crop.path("arrays"), encoded.path("coefficients"),
                      smoothed.path("coefficients"), crop.path("audio"), tracks.path("tracks"), item.data["track"],
                      item.video.subject_id)
    fit = inputs["fit"]
    upstream = (item.data, crop.result, inputs["mesh"].result, fit.result, inputs["agree"].result)
    checks = tuple(upstream_flags(*upstream))
    with np.load(fit.path("coefficients")) as z:
        residual = z["residual_px"] if fit.result.get("enabled") else None
    points = None
    if config.render.draw_landmarks:
        with np.load(inputs["mesh"].path("mesh")) as z:
            points = z["landmarks"]
    from ..qa.render import render_clip

    try:
        renderer = _renderer(config.encode.pack, budget.threads, config.render.detail_subdivisions)
        result = render_clip(files, renderer.model, config.render, out, crop_size=crop.result["size"],
                             renderer=renderer, other_flags=checks, threads=budget.threads, residual_px=residual,
                             mesh_points=points)
    except ClipInputError as e:
        raise ItemError(e.reason, str(e)) from None
    return with_face_checks(result, *upstream, out / OUTPUTS["metrics"].name)


def with_face_checks(result: dict, clip: dict, crop: dict, mesh: dict, fit: dict, agree: dict,
                     metrics_file: Path) -> dict:
    """Add the other stages' figures to the QA metrics and their flags to the clip's flags (the
    suspicion stays the QA metrics' own), in the record and in its metrics file alike."""
    result["metrics"].update(upstream_metrics(clip, crop, mesh, fit, agree))
    result["flags"] = upstream_flags(result, clip, crop, mesh, fit, agree)
    metrics_file.write_text(json.dumps(result, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    return result


STAGE = Stage(name="render", version=VERSION, run=run, result=RenderResult, config=("encode",), settings=RenderConfig,
              after=("track", "crop", "encode", "fit", "smooth", "mesh", "agree"), items=track.CLIPS, outputs=OUTPUTS,
              resources=Resources(threads=1, memory_mb=1536), flags=RENDER_FLAGS)
