"""The render stage's work for one clip: QA metrics, flags, the sampled frames' panels, the contact
sheet, the trajectory plot and, optionally, a full overlay video.

    model = RenderModel.from_pack(load_pack("standin"))
    result = render_clip(ClipFiles(clip, crop_video, crop_arrays, raw, smoothed, audio), model,
                         RenderConfig(), out_dir)

Frames are chosen from the metrics before any pixel is decoded (evenly spaced, plus the worst by
landmark error and shake), then the crop video is decoded once, front to back, keeping only those
frames: memory is bounded by the sampled frames, never the clip. Rendering costs most (pyrender on
Mesa's software rasteriser), so by default only the sampled frames are rendered.
"""

from __future__ import annotations

import contextlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import av
import cv2
import numpy as np

from vtfset.media.audio import read_wav
from vtfset.media.decode import codec_threads
from vtfset.media.encode import VideoWriter

from .config import RenderConfig, image_extension
from .inputs import ClipArrays, ClipFiles, ClipInputError, load_clip
from .metrics import THRESHOLD_NAMES, choose_frames, clip_metrics, crop_view, flags, unmeasured
from .panels import PanelRenderer, RenderModel
from .plot import audio_envelope, trajectory_plot
from .sheet import Tile, contact_sheet, write_exr, write_image

VERSION = "1"
from .files import FRAMES_DIR, METRICS, PLOT, SHEET, VIDEO  # noqa: E402,F401 - the render stage's names


def crop_frames(path: Path, wanted: set[int] | None, threads: int = 0) -> Iterator[tuple[int, np.ndarray]]:
    """(position, H x W x 3 RGB) for the wanted frame positions of the crop video (all when None),
    decoded with `threads` threads (0: FFmpeg's choice)."""
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            codec_threads(stream, threads)
            last = max(wanted) if wanted else None
            for k, frame in enumerate(container.decode(stream)):
                if wanted is None or k in wanted:
                    yield k, frame.to_ndarray(format="rgb24")
                if last is not None and k >= last:
                    return
    except av.error.FFmpegError as e:
        raise ClipInputError("undecodable", f"{path}: the crop video does not decode ({e})") from None


def _round(value):
    """Rounded for the record; a non-finite float (a zero-sized face box) becomes None, as JSON has
    no NaN or Infinity."""
    if isinstance(value, float):
        return round(value, 6) if np.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _round(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_round(v) for v in value]
    return value


def _caption(arrays: ClipArrays, per_frame: dict[str, np.ndarray], k: int, worst: bool,
             residual_px: np.ndarray | None = None) -> tuple[str, ...]:
    err = per_frame["landmark_error_smoothed"][k]
    jit = per_frame["jitter_smoothed"][k]
    head = f"{'WORST ' if worst else ''}frame {int(arrays.frame_index[k])}  t={arrays.time[k]:.2f}s"
    metrics = (f"lmk err {err:.3f}  jitter {jit:.4f}" if np.isfinite(err) else "no model landmarks")
    extra = f"face {per_frame['face_size'][k]:.0f}px (crop)"
    if arrays.scores is not None:
        extra += f"  score {arrays.scores[k]:.2f}" + ("  bridged (no detection)" if per_frame["bridged"][k] else "")
    if residual_px is not None:
        metrics += f"  fit {residual_px[k]:.1f}px" if residual_px[k] >= 0 else "  fit: no mesh"
    return head, metrics, extra


def draw_landmarks(panel: np.ndarray, detected: np.ndarray, embedding, vertices: np.ndarray, view) -> np.ndarray:
    """Face Mesh's points (green) and the head's embedded counterparts as posed and projected (red)."""
    out = np.ascontiguousarray(panel).copy()
    ids = embedding.point_ids if embedding.point_ids is not None else np.arange(len(embedding))
    fitted = view.project(embedding.locate(vertices[None])[0]) - 0.5  # continuous to OpenCV pixels
    for points, colour in ((np.asarray(detected)[ids, :2], (0, 200, 0)), (fitted, (230, 30, 30))):
        for x, y in np.round(points).astype(int):
            cv2.circle(out, (int(x), int(y)), 1, colour, -1, lineType=cv2.LINE_AA)
    return out


def render_clip(files: ClipFiles, model: RenderModel, config: RenderConfig, out: Path,
                crop_size: int | None = None, renderer: PanelRenderer | None = None,
                other_flags: tuple[str, ...] = (), threads: int = 0, residual_px: np.ndarray | None = None,
                mesh_points: np.ndarray | None = None) -> dict:
    """Render one clip's QA outputs into `out` (created if missing) and return its JSON-able record.

    `other_flags`: flags other stages raised on the clip (audio-visual sync, encoder agreement),
    listed on the contact sheet beside the QA flags so a reviewer sees every reason at once.
    `threads`: for decoding the crop video (0: FFmpeg's choice).
    `residual_px`: the fit's per-frame residual (512-crop pixels, -1 where unmeasured), captioned
    under each sampled frame. `mesh_points`: Face Mesh's N x 468 x 2+ points (OpenCV pixels), drawn
    with the head's embedded points when `config.draw_landmarks`.
    `renderer`: a PanelRenderer of `model` at `config.detail_subdivisions` to reuse across clips
    (its GL context and subdivided mesh cost about half a second to make); without one, the clip
    makes its own and closes it.

    Raises ClipInputError (with .reason) for a missing or unreadable crop, NaN coefficients or
    arrays that disagree; the message names the file.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    arrays = load_clip(files)
    if crop_size is None:
        with av.open(str(files.crop_video)) as container:
            crop_size = container.streams.video[0].codec_context.width
    measured = clip_metrics(arrays, model.head, crop_size, config.thresholds)
    metrics, per_frame = measured["clip"], measured["frames"]
    raised, ratios, suspicion = flags(metrics, config.thresholds)
    missing = unmeasured(metrics, model.head)
    worst_by, per_frame["badness"] = _worst_by(per_frame["badness"], metrics, residual_px)
    fps = _fps(arrays)
    even, worst = choose_frames(per_frame["badness"], config.sample_frames, config.worst_frames,
                                max(1, round(config.worst_min_gap_s * fps)))
    shown = sorted(set(even) | set(worst))
    if renderer is not None and (renderer.model is not model or renderer.subdivisions != config.detail_subdivisions):
        raise ValueError("render_clip: the renderer was made for another model or subdivision level")
    owned = renderer is None
    with PanelRenderer(model, config.detail_subdivisions) if owned else contextlib.nullcontext(renderer) as renderer:
        sampled = _render_sampled(files, arrays, per_frame, shown, set(worst), renderer, crop_size, config, out,
                                  threads, residual_px, mesh_points)
        if config.full_video:
            sampled.renders += _overlay_video(out / VIDEO, files, arrays, renderer, crop_size, fps, config, threads)
            sampled.written.append(VIDEO)

    subject = f"  subject {files.subject}" if files.subject else ""
    subtitle = (f"{len(arrays)} frames, {len(arrays) / fps:.1f} s{subject}   suspicion {suspicion:.2f}   "
                f"flags: {', '.join(list(raised) + [f for f in other_flags if f not in raised]) or 'none'}\n"
                + _summary(metrics) + _missing_note(missing, worst_by))
    ext = image_extension(config.image_format)
    sheet = contact_sheet(f"{files.clip_id}   crop | overlay | detail", subtitle, sampled.tiles,
                          config.sheet_panel_px, config.sheet_columns)
    write_image(out / f"{SHEET}.{ext}", sheet, config.image_format, config.jpeg_quality)
    _plot(files, arrays, shown, config, out / PLOT)

    result = _round({
        "clip": files.clip_id, "subject": files.subject, "frames": len(arrays), "fps": fps,
        "metrics": metrics, "flags": raised, "ratios": ratios, "suspicion": suspicion,
        "sampled": sampled.entries, "even_frames": even, "worst_frames": worst, "worst_by": worst_by,
        "unmeasured": missing,
        "detail": _detail_note(model, renderer),
        "sheet": f"{SHEET}.{ext}", "plot": PLOT, "video": VIDEO if config.full_video else None,
        "files": sorted(sampled.written + [f"{SHEET}.{ext}", PLOT, METRICS]), "renders": sampled.renders,
        "thresholds": {name: getattr(config.thresholds, name) for name in THRESHOLD_NAMES},
    })
    tmp = out / f".{METRICS}.partial"
    tmp.write_text(json.dumps(result, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    tmp.replace(out / METRICS)
    return result


@dataclass
class _Sampled:
    """The sampled frames' panels as the sheet shows them, their record entries, the files written."""
    tiles: list[Tile] = field(default_factory=list)
    entries: list[dict] = field(default_factory=list)
    written: list[str] = field(default_factory=list)
    renders: int = 0


def _render_sampled(files: ClipFiles, arrays: ClipArrays, per_frame: dict, shown: list[int], worst: set[int],
                    renderer: PanelRenderer, crop_size: int, config: RenderConfig, out: Path, threads: int,
                    residual_px: np.ndarray | None, mesh_points: np.ndarray | None) -> _Sampled:
    """crop | overlay | detail for each sampled frame, and its image (and displacement) files."""
    model, sm, ext = renderer.model, arrays.smoothed, image_extension(config.image_format)
    sampled = _Sampled()
    for k, crop in crop_frames(files.crop_video, set(shown), threads):
        vertices = renderer.posed(sm, k)
        view = crop_view(sm["cam"][k], arrays.crop224_from_crop, crop_size)
        overlay = renderer.overlay(crop, vertices, sm["tex"][k], sm["light"][k], view, config.overlay_alpha)
        if config.draw_landmarks and mesh_points is not None and model.head.landmarks_mesh is not None:
            overlay = draw_landmarks(overlay, mesh_points[k], model.head.landmarks_mesh, vertices, view)
        displacement = renderer.displacement(sm, k)
        detail = renderer.detail(vertices, displacement, sm["light"][k], view, config.detail_albedo, config.detail_gain)
        sampled.renders += 2
        panels = np.concatenate([crop, overlay, detail], axis=1)
        name = f"f{int(arrays.frame_index[k]):06d}"
        entry = {"position": k, "frame_index": int(arrays.frame_index[k]), "time": float(arrays.time[k]),
                 "worst": k in worst, "landmark_error": _finite(per_frame["landmark_error_smoothed"][k]),
                 "jitter": _finite(per_frame["jitter_smoothed"][k]), "badness": float(per_frame["badness"][k])}
        if config.frame_images:
            (out / FRAMES_DIR).mkdir(exist_ok=True)
            write_image(out / FRAMES_DIR / f"{name}.{ext}", panels, config.image_format, config.jpeg_quality)
            entry["image"] = f"{FRAMES_DIR}/{name}.{ext}"
            sampled.written.append(entry["image"])
        if config.keep_displacement and displacement is not None:
            (out / FRAMES_DIR).mkdir(exist_ok=True)
            write_exr(out / FRAMES_DIR / f"{name}_displacement.exr", displacement)
            entry["displacement"] = f"{FRAMES_DIR}/{name}_displacement.exr"
            sampled.written.append(entry["displacement"])
        sampled.tiles.append(Tile(panels, _caption(arrays, per_frame, k, k in worst, residual_px), k in worst))
        sampled.entries.append(entry)
    if len(sampled.tiles) != len(shown):
        raise ClipInputError("crop_ended_early", f"{files.crop_video}: {len(sampled.tiles)} of the {len(shown)} "
                                                 f"sampled frames decoded (the clip has {len(arrays)} frames)")
    return sampled


def _plot(files: ClipFiles, arrays: ClipArrays, shown: list[int], config: RenderConfig, path: Path) -> None:
    """Head rotation and jaw, raw against smoothed, over the audio's envelope when there is audio."""
    envelope = None
    if files.audio is not None and Path(files.audio).is_file():
        samples, rate = read_wav(files.audio)
        envelope = audio_envelope(samples, rate, arrays.time)
    trajectory_plot(path, f"{files.clip_id}: head rotation and jaw, raw vs smoothed", arrays.time,
                    arrays.raw["pose"], arrays.smoothed["pose"], envelope, shown, config.plot_dpi)


def _fps(arrays: ClipArrays) -> float:
    if len(arrays) < 2:
        return 30.0
    return float(1.0 / np.median(np.diff(arrays.time)))


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _worst_by(badness: np.ndarray, metrics: dict, residual_px: np.ndarray | None) -> tuple[str | None, np.ndarray]:
    """What ranks the frames for the WORST picks, and each frame's badness by it: the landmark
    error and shake against their thresholds (`badness` as measured); without landmarks, the fit's
    residual (pixels); else nothing (all NaN), and no frame is called worst."""
    if metrics.get("landmark_error") is not None:
        return "landmarks", badness
    if residual_px is not None and np.any(residual_px >= 0):
        return "fit residual", np.where(residual_px >= 0, residual_px, np.nan).astype(np.float64)
    return None, badness


def _missing_note(missing: dict[str, str], worst_by: str | None) -> str:
    """The sheet's lines on what it cannot show: a blank figure must not read as a clean one."""
    by_reason: dict[str, list[str]] = {}
    for name, reason in missing.items():
        by_reason.setdefault(reason, []).append(name.replace("_", " "))
    lines = [f"not measured: {', '.join(names)} ({reason})" for reason, names in by_reason.items()]
    if worst_by is None:
        lines.append("no WORST frames: nothing measured how bad a frame is")
    elif worst_by != "landmarks":
        lines.append(f"WORST frames by the {worst_by}")
    return "".join(f"\n{line}" for line in lines)


def _summary(metrics: dict) -> str:
    parts = []
    for key, label, fmt in (("landmark_error", "lmk err", "{:.3f}"), ("jitter_smoothed", "jitter", "{:.4f}"),
                            ("face_size_px", "face", "{:.0f}px"), ("detection_score", "score", "{:.2f}"),
                            ("interpolated_share", "interp", "{:.0%}"), ("identity_spread", "id spread", "{:.3f}")):
        if metrics.get(key) is not None:
            parts.append(f"{label} {fmt.format(metrics[key])}")
    return "  ".join(parts)


def _detail_note(model: RenderModel, renderer: PanelRenderer) -> str:
    if model.detail_decoder is None:
        return "no detail decoder: grey render without detail"
    if renderer.subdivision.uv is None:
        return f"{model.head.name} has no UV map: grey render without detail"
    return "UV displacement on the subdivided mesh"


def _overlay_video(path: Path, files: ClipFiles, arrays: ClipArrays, renderer: PanelRenderer, crop_size: int,
                   fps: float, config: RenderConfig, threads: int) -> int:
    """Every frame as crop | overlay, H.264, with the clip's audio (AAC) when it has one; returns renders."""
    tmp = path.with_name(f".{path.stem}.partial.mp4")
    sm = arrays.smoothed
    sound = files.audio is not None and Path(files.audio).is_file()
    samples, rate = read_wav(files.audio) if sound else (None, None)
    with VideoWriter(tmp, 2 * crop_size, crop_size, fps, crf=config.video_crf, preset="veryfast", threads=threads,
                     audio_rate=rate) as video:
        for k, crop in crop_frames(files.crop_video, None, threads):
            if k >= len(arrays):
                break
            view = crop_view(sm["cam"][k], arrays.crop224_from_crop, crop_size)
            overlay = renderer.overlay(crop, renderer.posed(sm, k), sm["tex"][k], sm["light"][k], view,
                                       config.overlay_alpha)
            video.write(np.concatenate([crop, overlay], axis=1))
        if sound:
            video.audio(samples)
        n = video.frames
    tmp.replace(path)
    return n
