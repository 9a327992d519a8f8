"""The crop stage: one clip's 512x512 face crops at 30 fps, their transforms and landmarks, and its
16 kHz mono audio.

The crop box follows DECA's bbox mode: side = mean face-box side x 1.25, centre moved down by 0.12 x
the mean side. Centre and side are smoothed over the clip (zero-phase Gaussian), so the crop glides
instead of shaking with the detector's noise, narrower where the face shakes (camera shake, which
the crop follows: vtfset/media/motion.py), then each frame is warped into the crop with
replicated borders. The 3x3 transform from source pixels (of the upright frame) to crop pixels is
kept per frame, so anything found in the crop maps back to the source.

On the way it measures two picture checks on the source frames (vtfset/media/quality.py): the
face's blur and the longest span over which the face does not change, flagging `blurred_face` and
`frozen_picture` past `crop.max_blur` and `crop.max_frozen_s`.

Outputs: `crop.mp4` (H.264), `crop.npz` (transform N x 3 x 3, landmarks N x 5 x 2 in crop pixels,
box N x 4 in source pixels, frame_index, time, detected: whether the detector ran on the frame
and found the face, rather than the landmarks being interpolated), `audio.wav` (16-bit PCM mono).
"""

from __future__ import annotations

from pathlib import Path
from typing import TypedDict

import numpy as np

from ..geometry import apply_transforms, crop_transforms, deca_squares
from ..lazy import lazy_module
from ..media.audio import AudioError, read_span, sample_range, write_wav
from ..media.decode import DecodeError, frames_at_rate, to_rgb
from ..media.encode import VideoWriter
from ..media.motion import follow_smooth
from ..media.quality import FrozenSpan, blur
from ..media.warp import warp, warp_yuv420, yuv420_planes
from ..qa.flag import Flag
from ..runner import Budget, ConfigView, File, Item, ItemError, Result, Stage
from . import track

av = lazy_module("av")

VERSION = "6"  # 2: repeated frames and padded audio checked; 3: `detected` mask; 4: smoothing follows shake;
# 5: 4:2:0 sources warped in YUV; 6: the face's blur and frozen spans, and their flags
BLURRED = Flag("blurred_face", "blur", "crop.max_blur", "above",
               "the face is blurred (out of focus, motion blur, a low-resolution upload): Crete's blur of the face")
FROZEN = Flag("frozen_picture", "frozen_s", "crop.max_frozen_s", "above",
              "the picture stands still for a while (a frozen stream, a still photograph over speech)")
OUTPUTS = {
    "video": File("crop.mp4", "video/mp4"),
    "arrays": File("crop.npz", "npz"),
    "audio": File("audio.wav", "audio/wav"),
}


class CropResult(TypedDict):
    """What the stages after crop (and the shards, QA and the benches) read of a clip's record."""
    frames: int
    fps: float
    start_s: float  # source time of the clip's first frame
    seconds: float
    size: int  # the crop's side, pixels
    sample_rate: int
    flags: list


def run(item: Item, inputs: dict[str, Result], config: ConfigView, out: Path, budget: Budget) -> dict:
    tracks, clip, cfg, media = inputs["track"], item.data, config.crop, config.media
    fps, size, path = media.fps, media.crop_size, item.video.path
    a, b, ti = clip["start_frame"], clip["stop_frame"], clip["track"]
    with np.load(tracks.path("tracks")) as arrays:
        frames = arrays[f"t{ti}_frames"]
        sel = slice(int(a - frames[0]), int(b - frames[0]))
        boxes, marks = arrays[f"t{ti}_boxes"][sel], arrays[f"t{ti}_landmarks"][sel]
        detected = arrays[f"t{ti}_detected"][sel]
    square = follow_smooth(deca_squares(boxes, cfg.box_scale, cfg.centre_shift), cfg.smooth_s * fps, cfg.follow)
    m = crop_transforms(square, size)
    origin = tracks.result["origin_s"]

    # One x264 thread, whatever the budget: its output depends on its thread count, and one thread
    # makes the crop the same bytes on any machine and worker count (and costs the least CPU per
    # frame: 3.6 ms against 5.8 with x264's own threads; media/decode.py).
    with VideoWriter(out / OUTPUTS["video"].name, size, size, fps, crf=cfg.crf, preset=cfg.preset,
                     threads=1) as video:
        times, repeated, shown = [], 0, None
        frozen, blurs, distinct = FrozenSpan(cfg.frozen_change), [], 0
        try:
            for gf in frames_at_rate(path, fps, origin, a, b, threads=budget.threads):
                if gf.frame is shown:
                    repeated += 1
                else:
                    grey = _grey(gf.frame)
                    frozen.update(grey, boxes[gf.index - a], gf.source_time)
                    if distinct % cfg.blur_every == 0:
                        blurs.append(blur(grey, boxes[gf.index - a], cfg.blur_face_px))
                    distinct += 1
                shown = gf.frame
                out_frame = _crop_frame(gf.frame, m[gf.index - a], size, cfg.interpolation)
                if video.frames == 0:
                    # The crop keeps the source's YUV values, so it carries the source's colour tags.
                    video.match_colour(out_frame)
                video.write(out_frame)
                times.append(gf.time)
        except DecodeError as e:
            raise ItemError("undecodable", str(e)) from None
    written = video.frames
    if written != b - a:
        raise ItemError("video_ended_early", f"{path}: clip frames [{a}, {b}) at {fps} fps, "
                                             f"but the video gave {written}")

    if written and repeated / written > media.max_repeated_share:
        raise ItemError("mostly_repeated", f"{path}: {repeated} of the clip's {written} frames repeat the frame "
                                           f"before (more than media.max_repeated_share = {media.max_repeated_share})")

    g0, g1 = sample_range(a, b, fps, media.sample_rate)
    try:
        samples, padded = read_span(path, origin, g0, g1, media.sample_rate)
    except AudioError as e:
        raise ItemError("no_audio", str(e)) from None
    if g1 > g0 and padded / (g1 - g0) > media.max_padded_audio_share:
        raise ItemError("mostly_padded_audio", f"{path}: {padded} of the clip's {g1 - g0} audio samples are "
                                               "silence padded in where the source has no audio (more than "
                                               f"media.max_padded_audio_share = {media.max_padded_audio_share})")
    write_wav(out / OUTPUTS["audio"].name, samples, media.sample_rate)

    np.savez(out / OUTPUTS["arrays"].name, transform=m.astype(np.float64), landmarks=apply_transforms(m, marks).astype(np.float32),
             box=boxes.astype(np.float32), frame_index=np.arange(a, b, dtype=np.int32),
             time=np.asarray(times, dtype=np.float64), detected=detected.astype(bool))
    face_blur = float(np.median(blurs)) if blurs else None
    flags = [f.name for f, bad in ((BLURRED, face_blur is not None and face_blur > cfg.max_blur),
                                   (FROZEN, frozen.longest_s > cfg.max_frozen_s)) if bad]
    return {"frames": written, "start_frame": a, "stop_frame": b, "start_s": origin + a / fps,
            "blur": None if face_blur is None else round(face_blur, 4), "frozen_s": round(frozen.longest_s, 3),
            "flags": flags,
            "seconds": written / fps, "fps": fps, "size": size, "audio_samples": g1 - g0, "repeated_frames": repeated,
            "audio_padded_samples": padded, "sample_rate": media.sample_rate,
            "crop_side_px": [round(float(square[:, 2].min()), 2), round(float(square[:, 2].max()), 2)]}


def _grey(frame: av.VideoFrame) -> np.ndarray:
    """The upright frame's luma."""
    grey = frame.to_ndarray(format="gray")
    turns = round(frame.rotation / 90) % 4
    return np.ascontiguousarray(np.rot90(grey, k=turns)) if turns else grey


def _crop_frame(frame: av.VideoFrame, m: np.ndarray, size: int, interpolation: str) -> av.VideoFrame:
    """One source frame warped into the crop: straight from its YUV planes when it is plain 4:2:0,
    else through RGB (whose frame the encoder converts with the default BT.601 matrix)."""
    planes = yuv420_planes(frame) if size % 2 == 0 else None
    if planes is None:
        rgb, _ = to_rgb(frame)
        return av.VideoFrame.from_ndarray(warp(rgb, m, size, interpolation), format="rgb24")
    out = av.VideoFrame.from_ndarray(warp_yuv420(planes, m, size, interpolation), format="yuv420p")
    out.colorspace, out.color_range = frame.colorspace, frame.color_range
    return out


STAGE = Stage(name="crop", version=VERSION, run=run, result=CropResult, config=("media", "crop"), after=("track",),
              items=track.CLIPS, outputs=OUTPUTS, flags=(BLURRED, FROZEN))
