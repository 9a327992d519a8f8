"""The track stage: one streaming pass over a video finds its shot cuts and face tracks and cuts
them into clips.

Frames are taken at the recipe's rate (30 fps) by presentation time, scaled down once for the
detector (at most 640 px) and again for the cut detector. RetinaFace runs on every stride-th frame
of a shot, tracks link its detections, the dominant speaker of each shot is kept, and the frames
where that face is large and confident enough become clips of 2-20 s. Every frame not in a clip is
counted with its reason, and so is every dropped track.

Each clip's entry also carries two picture checks: the share of its detector frames with a second
face (another track's face at least `track.second_face_ratio` of the speaker's size) and the
camera's shake over its frames, flagged `second_face` and `camera_shake` past their thresholds.

Outputs: `tracks.npz` (per kept track: frame indices, boxes, landmarks, scores, in source pixels of
the upright frame) and the record's result, whose `clips` list names the crop stage's items.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TypedDict

import numpy as np

from ..face.retinaface import RetinaFace
from ..face.tracker import Track, Tracker
from ..geometry import face_side
from ..manifest import clip_id
from ..media.clips import NO_FACE, NOT_DOMINANT, TIMESTAMP_GAP, SegmentRules, count_drops, split_run, usable_runs
from ..media.decode import DecodeError, frames_at_rate, to_rgb, upright_size, video_origin
from ..media.motion import CameraMotion, off_line
from ..media.quality import camera_shake
from ..media.shots import ShotDetector
from ..qa.flag import Flag
from ..runner import EMPTY, Budget, ConfigView, File, Item, ItemError, PerClip, Resources, Result, Stage
from ..settings import ConfigError, section, setting


class TrackResult(TypedDict):
    """What the stages after track read of a video's record."""
    fps: float
    origin_s: float  # source time of the grid's frame 0: crop and mesh decode from it
    frames: int
    clips: list  # {"id", "track", "start_frame", "stop_frame", picture checks}: the per-clip items


@section
class TrackConfig:
    """Shot cuts, face detection and tracking, and clip segmentation (the track stage)."""

    require_audio: bool = setting(True, "drop a video without an audio stream (reason no_audio)")
    detect_max_side: int = setting(640, "frames are scaled to at most this many pixels on their long side "
                                     "for detection", min=64, max=4096)
    detect_stride: int = setting(5, "run the detector on every n-th frame; frames between are interpolated",
                              min=1, max=60)
    detect_score: float = setting(0.5, "RetinaFace score below which a detection is discarded", min=0.0, max=1.0)
    nms_iou: float = setting(0.4, "non-maximum suppression overlap of the detector", min=0.0, max=1.0)
    link_iou: float = setting(0.3, "box overlap that links a detection to a track", min=0.0, max=1.0)
    link_landmarks: float = setting(0.5, "mean landmark distance (in face sizes) that still links a detection "
                                      "when the boxes do not overlap enough", min=0.0, max=5.0)
    max_gap_s: float = setting(0.5, "longest run of missed detections a track survives (interpolated)",
                            min=0.0, max=10.0)
    shot_threshold: float = setting(30.0, "mean HSV change (0-255) between consecutive frames that marks a cut",
                                 min=1.0, max=255.0)
    min_shot_s: float = setting(0.5, "shortest shot; a cut sooner after the last one is ignored (flashes)",
                             min=0.0, max=60.0)
    keep: str = setting("dominant", "which tracks become clips: the dominant speaker of each shot "
                                 "(longest x largest) or all", choices=("dominant", "all"))
    min_face_px: float = setting(128.0, "smallest face (mean box side, source pixels) a clip frame may have",
                              min=0.0, max=8192.0)
    min_score: float = setting(0.8, "lowest detection score a clip frame may have", min=0.0, max=1.0)
    follow_camera: bool = setting(True, "add the camera's shake (phase correlation between frames) to the boxes "
                                     "interpolated between detections (vtfset/media/motion.py)")
    min_clip_s: float = setting(2.0, "shortest clip (the paper's sentences)", min=0.1, max=600.0)
    max_clip_s: float = setting(20.0, "longest clip; longer runs are split evenly", min=0.1, max=600.0)
    second_face_ratio: float = setting(0.4, "another face at least this x the clip's face side, on the same detector "
                                            "frame, counts as a second face", min=0.0, max=10.0)
    max_second_face_share: float = setting(0.2, "share of the clip's detector frames with a second face above which "
                                                "the clip is flagged second_face", min=0.0, max=1.0)
    max_camera_shake: float = setting(0.03, "camera path's mean second difference over the clip's source frames, in "
                                            "face sizes, above which the clip is flagged camera_shake", min=0.0,
                                      max=10.0)

    def _check(self, where: str) -> None:
        if self.max_clip_s < self.min_clip_s:
            raise ConfigError(f"{where}max_clip_s: got {self.max_clip_s}, expected >= min_clip_s ({self.min_clip_s})")


VERSION = "5"  # 2: timestamp gaps end tracks; 3: a video with no clip says why (status counts it); 4: camera shake;
# 5: each clip's second-face share and camera shake, and their flags
SECOND_FACE = Flag("second_face", "second_face_share", "track.max_second_face_share", "above",
                   "another face (a second person, a poster, a screen) beside the speaker's in many detector frames")
CAMERA_SHAKE = Flag("camera_shake", "camera_shake", "track.max_camera_shake", "above",
                    "the camera shakes (hand-held): the crop follows it, but fast shake blurs the face")
OUTPUTS = {"tracks": File("tracks.npz", "npz")}
CLIPS = PerClip("track", "clips")  # the item kind of every per-clip stage: the clips this stage lists


@lru_cache(maxsize=2)
def detector(score: float, nms_iou: float, threads: int) -> RetinaFace:
    """One onnxruntime session per worker process, reused for every video it tracks."""
    return RetinaFace(score, nms_iou, threads=threads)


def _span(item: Item, fps: float) -> tuple[int, int | None]:
    first = round(item.video.start * fps) if item.video.start is not None else 0
    stop = round(item.video.end * fps) if item.video.end is not None else None
    return first, stop


def _keep(tracks: list[Track], mode: str) -> tuple[list[Track], list[Track]]:
    if mode == "all":
        return tracks, []
    best: dict[int, Track] = {}
    for t in tracks:
        if t.shot not in best or t.weight() > best[t.shot].weight():
            best[t.shot] = t
    kept = [t for t in tracks if best[t.shot] is t]
    return kept, [t for t in tracks if best[t.shot] is not t]


def second_face_share(own: Track, tracks: list[Track], a: int, b: int, ratio: float) -> float:
    """Share of the detector frames of `own` in [a, b) where another track has a face at least
    `ratio` x as large: a second person in the picture, who may be the one speaking."""
    others: dict[int, float] = {}
    for t in tracks:
        if t is not own:
            for frame, face in zip(t.frames, t.faces):
                others[frame] = max(others.get(frame, 0.0), face.side)
    mine = [(f, face.side) for f, face in zip(own.frames, own.faces) if a <= f < b]
    if not mine:
        return 0.0
    return sum(others.get(f, 0.0) >= ratio * side for f, side in mine) / len(mine)


def _checks(own: Track, tracks: list[Track], a: int, b: int, path: np.ndarray, distinct: list[int], first: int,
            cfg) -> dict:
    """A clip's second-face share and camera shake, and the flags they raise."""
    share = second_face_share(own, tracks, a, b, cfg.second_face_ratio)
    rows = [i - first for i in distinct if a <= i < b and i - first < len(path)]
    side = float(np.mean([f.side for f, frame in zip(own.faces, own.frames) if a <= frame < b] or
                         [f.side for f in own.faces]))
    shake = camera_shake(path[rows], side) if len(path) else 0.0
    flags = [f.name for f, bad in ((SECOND_FACE, share > cfg.max_second_face_share),
                                   (CAMERA_SHAKE, shake > cfg.max_camera_shake)) if bad]
    return {"second_face_share": round(share, 4), "camera_shake": round(shake, 5), "flags": flags}


@dataclass
class Scan:
    """What one pass over a video's frames found: its face tracks, shot cuts, timestamp gaps and the
    camera's path."""
    first: int  # the span's first grid frame
    frames: int  # grid frames in the span
    size: tuple[int, int]  # upright frame size
    tracks: list[Track]
    cuts: list[int]  # grid frames that start a new shot
    gaps: list[int]  # grid frames too far into a gap of the source's timestamps
    camera_path: np.ndarray  # N x 2, the camera's cumulative motion in source pixels
    distinct: list[int]  # grid frames that show a new source frame (repeats tell nothing of shake)


def scan(path: str, fps: float, origin: float, first: int, stop: int | None, cfg, max_repeat_s: float,
         threads: int) -> Scan:
    """Decode the span once on the output grid: shot cuts on every new source frame, the face
    detector every `detect_stride` frames of a shot (and on a shot's last frame), tracks linked
    across detections, the camera's motion between frames."""
    faces_detector = detector(cfg.detect_score, cfg.nms_iou, threads)
    shots = ShotDetector(cfg.shot_threshold, max(1, round(cfg.min_shot_s * fps)))
    tracker = Tracker(cfg.link_iou, cfg.link_landmarks, max(cfg.detect_stride, round(cfg.max_gap_s * fps)))
    cuts, gaps, n, shot_start, size = [], [], 0, first, None
    camera, shake = CameraMotion(), []  # the camera's cumulative path, source pixels, per grid frame
    distinct: list[int] = []
    cached_source, small, scale = None, None, 1.0
    last: tuple[int, np.ndarray, float] | None = None  # the previous frame, if not yet detected on

    def detect(index: int, image: np.ndarray, image_scale: float) -> None:
        found = faces_detector.detect(image)
        for f in found:  # back to source pixels of the upright frame
            f.box[:] /= image_scale
            f.landmarks[:] /= image_scale
        tracker.update(index, found)

    try:
        for gf in frames_at_rate(path, fps, origin, first, stop, threads=threads):
            n = gf.index + 1 - first
            if gf.time - gf.source_time > max_repeat_s:
                # No face is tracked across the gap: tracks end at its start, as at a cut.
                if not gaps or gaps[-1] != gf.index - 1:
                    if last is not None:
                        detect(*last)
                        last = None
                    tracker.cut()
                gaps.append(gf.index)
                shot_start = gf.index + 1
                continue
            moved = (0.0, 0.0)
            if gf.frame is not cached_source:  # a repeated source frame is converted once
                small, scale = to_rgb(gf.frame, cfg.detect_max_side)
                cached_source, size = gf.frame, upright_size(gf.frame)
                distinct.append(gf.index)
                if cfg.follow_camera:
                    moved = camera.update(small)
            is_cut, _ = shots.update(small)
            if is_cut:
                moved = (0.0, 0.0)
            at = shake[-1] if shake else (0.0, 0.0)
            shake.extend([at] * (gf.index - first - len(shake)))  # frames skipped in a timestamp gap
            shake.append((at[0] + moved[0] / scale, at[1] + moved[1] / scale))
            if is_cut:
                # Detect on the shot's last frame too, so its tracks reach the cut instead of
                # stopping up to a stride short of it.
                if last is not None:
                    detect(*last)
                cuts.append(gf.index)
                tracker.cut()
                shot_start = gf.index
            if (gf.index - shot_start) % cfg.detect_stride == 0:
                detect(gf.index, small, scale)
                last = None
            else:
                last = (gf.index, small, scale)
    except DecodeError as e:
        raise ItemError("undecodable", str(e)) from None
    if last is not None:
        detect(*last)
    if n == 0:
        raise ItemError("no_frames", f"{path}: no frames in the requested span")
    return Scan(first, n, size, tracker.finish(), cuts, gaps, np.asarray(shake, dtype=np.float64).reshape(-1, 2),
                distinct)


@dataclass
class Segments:
    clips: list[dict]  # each clip's id, track, frame span and picture checks
    arrays: dict[str, np.ndarray]  # the kept tracks' per-frame boxes, landmarks, ... (tracks.npz)
    tracks: list[dict]  # a summary of each kept track
    frame_drops: Counter  # frames in no clip, by reason
    drops: dict  # frames, tracks and clips dropped, by reason


def segment(video_id: str, found: Scan, cfg, fps: float) -> Segments:
    """Cut the kept tracks into clips (faces large and confident enough, min..max clip length), with
    each clip's picture checks."""
    first, n, path = found.first, found.frames, found.camera_path
    kept, others = _keep(found.tracks, cfg.keep)
    rules = SegmentRules(cfg.min_face_px, cfg.min_score, max(1, round(cfg.min_clip_s * fps)),
                         max(1, round(cfg.max_clip_s * fps)))
    labels = np.full(n, NO_FACE, dtype=object)
    labels[np.asarray(found.gaps, dtype=int) - first] = TIMESTAMP_GAP
    for t in others:
        labels[t.first - first:t.last + 1 - first] = NOT_DOMINANT
    clips, arrays, summaries, clip_drops = [], {}, [], Counter()
    for ti, t in enumerate(kept):
        d = t.dense()
        if cfg.follow_camera and len(path):
            # Between two detections the boxes are a straight line; the camera's shake is not.
            off = off_line(path[t.first - first:t.last + 1 - first], d["detected"]).astype(np.float32)
            d["boxes"] += np.concatenate([off, off], axis=1)
            d["landmarks"] += off[:, None, :]
        sides = face_side(d["boxes"])
        reason, runs = usable_runs(sides, d["scores"], rules)
        labels[t.first - first:t.last + 1 - first] = reason
        for a, b in runs:
            pieces = split_run(a, b, rules)
            if not pieces:
                clip_drops["too_short"] += 1
            for ca, cb in pieces:
                clips.append({"id": clip_id(video_id, len(clips)), "track": ti,
                              "start_frame": t.first + ca, "stop_frame": t.first + cb,
                              **_checks(t, found.tracks, t.first + ca, t.first + cb, path, found.distinct, first,
                                        cfg)})
        for key, value in d.items():
            arrays[f"t{ti}_{key}"] = value
        summaries.append({"track": ti, "shot": t.shot, "first_frame": t.first, "last_frame": t.last,
                          "detections": len(t.frames), "mean_side_px": round(float(sides.mean()), 2)})
    frame_drops = count_drops(n, [(c["start_frame"] - first, c["stop_frame"] - first) for c in clips], labels)
    short_tracks = sum(1 for s in range(len(kept)) if not any(c["track"] == s for c in clips))
    drops = {"frames": dict(sorted(frame_drops.items())),
             "tracks": dict(Counter({NOT_DOMINANT: len(others), "no_clip": short_tracks})),
             "clips": dict(clip_drops)}
    return Segments(clips, arrays, summaries, frame_drops, drops)


def run(item: Item, inputs: dict[str, Result], config: ConfigView, out: Path, budget: Budget) -> dict:
    probe, cfg, fps = inputs["probe"].result, config.track, config.media.fps
    path = item.video.path
    if not probe["audio"] and cfg.require_audio:
        raise ItemError("no_audio", f"{path}: no audio stream (set track.require_audio = false to keep it)")
    origin = video_origin(path)
    first, stop = _span(item, fps)
    found = scan(path, fps, origin, first, stop, cfg, config.media.max_repeat_s, budget.threads)
    cut = segment(item.id, found, cfg, fps)
    np.savez_compressed(out / OUTPUTS["tracks"].name, **cut.arrays)
    # A video that yields no clip is done, not failed; its commonest frame drop reason says why.
    empty = {EMPTY: f"no_clips: {cut.frame_drops.most_common(1)[0][0]}"} if not cut.clips and cut.frame_drops else {}
    return {
        "fps": fps, "origin_s": origin, "first_frame": first, "frames": found.frames, "size": list(found.size),
        "cuts": found.cuts, "gap_frames": len(found.gaps), "tracks": cut.tracks, "clips": cut.clips,
        "drops": cut.drops, **empty,
    }


STAGE = Stage(name="track", version=VERSION, run=run,
              result=TrackResult, config=("media",), settings=TrackConfig, after=("probe",),
              outputs=OUTPUTS, resources=Resources(threads=2, memory_mb=1024), flags=(SECOND_FACE, CAMERA_SHAKE))
