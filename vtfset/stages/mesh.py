"""The mesh stage: dense face landmarks on every crop frame, the mouth opening, audio-visual sync.

The crop stage's five landmarks are the detector's on every stride-th frame and interpolated in
between, so under fast motion they lag the face. Here MediaPipe Face Mesh (vtfset/face/mesh.py)
measures 468 points on every frame of the 512 crop: the first frame's region is the crop's centre
square (x `mesh.crop_margin`, eyes levelled by the five points), each next frame's comes from the
frame before (MediaPipe's own tracking), and a frame whose face presence falls below
`mesh.min_presence` restarts from the crop. From the mesh: the mouth opening per frame (inner lips
over the outer eye corners), a geometric head-pose proxy, and how far the five points are from the
mesh's on frames the detector saw and on frames it did not.

On every `mesh.mouth_detail_every`-th frame the mouth's edge strength is compared with the face's
(`mouth_detail`): a covered mouth reads far below an open one and is flagged `mouth_occluded`.

The lips' shape is related to the audio by the sync model (a CCA learned on real in-sync clips,
vtfset/media/sync.py) at every lag in +-`sync.max_lag_s`: best lag, its peak and a confidence. A clip with no sync (a voice-over,
another speaker, the wrong audio) or a lag beyond `sync.max_offset_s` is flagged, and dropped
when `sync.action = "drop"` (reasons no_av_sync, av_offset).

Output `mesh.npz`: landmarks N x 468 x 3 (crop pixels; z relative depth on x's scale), presence N,
measured N (the frame's face presence passed), mouth N, head_angles N x 3 (pitch, yaw, roll in
degrees), envelope N (the audio's log RMS per frame), sync_lags and sync_curve (frames, the model's weighted canonical correlation).
"""

from __future__ import annotations

import time
from functools import lru_cache
from pathlib import Path
from typing import TypedDict

import numpy as np

from ..face.mesh import (FaceMesh, MeshUnavailable, Roi, head_angles, mouth_detail, mouth_opening, roi_from_five,
                         roi_from_landmarks)
from ..lazy import lazy_module
from ..media.audio import read_wav
from ..media.decode import codec_threads
from ..media.sync import NO_SYNC, OFFSET, SyncModel, SyncModelError, envelope, measure, model_path, sha256
from ..qa.flag import Flag
from ..runner import Budget, ConfigView, File, Item, ItemError, Resources, Result, Stage, StageRefused
from ..settings import section, setting
from . import track

av = lazy_module("av")


class MeshResult(TypedDict):
    """What the stages after mesh (and the shards) read of a clip's record."""
    frames: int
    fps: float
    sync: dict  # SyncResult.record(): lag_frames, lag_s, correlation, confidence, flag, message
    flags: list


@section
class MeshConfig:
    """Dense face landmarks (MediaPipe Face Mesh) on every crop frame and the mouth opening (the mesh stage)."""

    crop_margin: float = setting(1.2, "the first frame's mesh input is a square of the crop's side x this about its "
                                   "centre (Face Mesh wants ~1.5 face boxes; the crop is 1.25)", min=0.5, max=3.0)
    min_presence: float = setting(0.5, "Face Mesh's face presence below which a frame's tracked region restarts from "
                                    "the crop; still below: the frame counts as unmeasured", min=0.0, max=1.0)
    max_unmeasured_share: float = setting(0.5, "drop a clip (reason no_face_mesh) when more of its frames than this "
                                            "have no face by Face Mesh", min=0.0, max=1.0)
    threads: int = setting(1, "LiteRT threads per worker (one 192x192 face is ~2 ms on one core)", min=1, max=64,
                        speed=True)
    mouth_detail_every: int = setting(5, "measure the mouth's detail on every n-th crop frame", min=1, max=1000)
    min_mouth_detail: float = setting(0.8, "the mouth's mean edge strength over the face's, below which the clip is "
                                           "flagged mouth_occluded (an open mouth's lips and teeth have more edges "
                                           "than the face on average: 1.2-2.2 on 21 real clips)", min=0.0, max=100.0)


VERSION = "3"  # 2: sync by the learned lips-audio model; 3: the mouth's detail (an occluded mouth)
OCCLUDED = Flag("mouth_occluded", "mouth_detail", "mesh.min_mouth_detail", "below",
                "the mouth is covered (a hand, a microphone): the mouth's detail is far below the face's")
# The sync flags (vtfset/media/sync.py names them): no sync on either figure, or a lag beyond the limit.
FLAGS = (Flag(NO_SYNC, "sync_correlation", "sync.min_correlation", "below",
              "the mouth does not follow the audio (another speaker, dubbed or wrong audio): the lips-audio peak"),
         Flag(NO_SYNC, "sync_confidence", "sync.min_confidence", "below",
              "the mouth does not follow the audio: the peak stands too little above the other lags"),
         Flag(OFFSET, "sync_lag_ms", "sync.max_offset_s", "above",
              "the audio is early or late against the mouth by more than the limit", scale=1000.0, absolute=True),
         OCCLUDED)
OUTPUTS = {"mesh": File("mesh.npz", "npz")}
NO_MESH = "no_face_mesh"
# The mesh points nearest the detector's five (eye centres, nose tip, mouth corners), image order:
# the face's right eye (on the image's left) first, as RetinaFace's landmarks.
FIVE = ((33, 133), (263, 362), (1,), (61,), (291,))


def five_from_mesh(points: np.ndarray) -> np.ndarray:
    """N x 468 x 3 -> N x 5 x 2: the mesh's counterparts of the detector's five landmarks."""
    return np.stack([points[:, list(idx), :2].mean(1) for idx in FIVE], axis=1)


@lru_cache(maxsize=2)
def _mesh(threads: int) -> FaceMesh:
    """One interpreter per worker process, reused for every clip."""
    return FaceMesh(threads)


@lru_cache(maxsize=2)
def _sync_model(path: str) -> SyncModel:
    return SyncModel.load(path)


def prepare(config: ConfigView, workspace: Path) -> dict:
    """Refuse the run in seconds when a model file or its runtime is missing; the sync model's
    checksum is part of every clip's fingerprint (a retrained model remeasures every clip)."""
    try:
        _mesh(1)
        _sync_model(config.sync.model)
    except MeshUnavailable as e:
        raise StageRefused(f"mesh: {e}") from None
    except SyncModelError as e:
        raise StageRefused(f"mesh: sync.model: {e}") from None
    return {"sync_model": sha256(model_path(config.sync.model))}


def track_mesh(frames, first_rois: list[Roi], mesh: FaceMesh, min_presence: float):
    """Landmarks and presence for each frame, each frame's region from the frame before."""
    points, presence, roi = [], [], None
    for rgb, first in zip(frames, first_rois):
        p, s = mesh.landmarks(rgb, roi or first)
        if s < min_presence and roi is not None:  # lost: start again from the crop
            p, s = mesh.landmarks(rgb, first)
        points.append(p)
        presence.append(s)
        roi = roi_from_landmarks(p) if s >= min_presence else None
    return np.asarray(points, np.float32).reshape(-1, 468, 3), np.asarray(presence, np.float32)


def _frames(path: Path, threads: int, greys: dict[int, np.ndarray], every: int):
    """The crop's frames as RGB, keeping every `every`-th one's luma in `greys` by index."""
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            codec_threads(stream, threads)
            for i, frame in enumerate(container.decode(stream)):
                if i % every == 0:
                    greys[i] = frame.to_ndarray(format="gray")
                yield frame.to_ndarray(format="rgb24")
    except av.error.FFmpegError as e:
        raise ItemError("undecodable", f"{path}: {e}") from None


def _median(x: np.ndarray) -> float | None:
    return round(float(np.median(x)), 4) if len(x) else None


def run(item: Item, inputs: dict[str, Result], config: ConfigView, out: Path, budget: Budget) -> dict:
    crop, cfg, fps = inputs["crop"], config.mesh, config.media.fps
    size = crop.result["size"]
    with np.load(crop.path("arrays")) as z:
        five = z["landmarks"]
        detected = z["detected"] if "detected" in z.files else None
    firsts = [roi_from_five(m, ((size - 1) / 2, (size - 1) / 2), size * cfg.crop_margin) for m in five]
    started = time.perf_counter()
    greys: dict[int, np.ndarray] = {}
    points, presence = track_mesh(_frames(crop.path("video"), budget.threads, greys, cfg.mouth_detail_every), firsts, _mesh(max(1, min(cfg.threads, budget.threads))),
                                  cfg.min_presence)
    mesh_s = time.perf_counter() - started
    n = len(points)
    if n != len(five):
        raise ItemError("crop_ended_early", f"{crop.path('video')}: {n} frames decoded, {crop.path('arrays')} "
                                            f"has {len(five)}")
    measured = presence >= cfg.min_presence
    if n == 0 or 1 - measured.mean() > cfg.max_unmeasured_share:
        raise ItemError(NO_MESH, f"{crop.path('video')}: Face Mesh finds no face (presence < {cfg.min_presence}) "
                                 f"on {int((~measured).sum())} of {n} frames (more than mesh.max_unmeasured_share "
                                 f"= {cfg.max_unmeasured_share})")
    mouth = mouth_opening(points.astype(np.float64))
    details = [d for i, grey in greys.items() if measured[i] and (d := mouth_detail(grey, points[i])) is not None]
    detail = round(float(np.median(details)), 4) if details else None
    occluded = detail is not None and detail < cfg.min_mouth_detail
    angles = head_angles(points)
    samples, rate = read_wav(crop.path("audio"))
    sync, lags, curve = measure(samples, rate, points, fps, config.sync, _sync_model(config.sync.model), measured)
    if sync.flag and config.sync.action == "drop":
        raise ItemError(sync.flag, f"{crop.path('audio')}: {sync.message} (sync.action = \"drop\")")

    # How far the detector's five points (interpolated between its runs) are from the mesh's, in
    # face sizes (outer eye corners' distance): the error issue 13 saw under fast motion.
    eyes = np.linalg.norm(points[:, 263, :2] - points[:, 33, :2], axis=-1)
    error = np.linalg.norm(five - five_from_mesh(points), axis=-1).mean(1) / np.maximum(eyes, 1e-6)
    ok = measured & np.isfinite(error)
    seen = detected if detected is not None else np.zeros(n, bool)
    np.savez(out / OUTPUTS["mesh"].name, landmarks=points, presence=presence, measured=measured,
             mouth=mouth.astype(np.float32), head_angles=angles.astype(np.float32),
             envelope=envelope(samples, rate, np.arange(n) / fps, config.sync.envelope_s).astype(np.float32),
             sync_lags=lags.astype(np.int32), sync_curve=curve.astype(np.float32))
    return {
        "frames": n, "fps": fps, "measured_share": round(float(measured.mean()), 4),
        "presence_min": round(float(presence.min()), 4), "mesh_ms_per_frame": round(1000 * mesh_s / n, 3),
        "detected_share": None if detected is None else round(float(detected.mean()), 4),
        "five_point_error": {"detected": _median(error[ok & seen]), "interpolated": _median(error[ok & ~seen])},
        "mouth": {"median": round(float(np.median(mouth)), 4), "p95": round(float(np.percentile(mouth, 95)), 4)},
        "mouth_detail": detail,
        "sync": sync.record(), "flags": ([sync.flag] if sync.flag else []) + ([OCCLUDED.name] if occluded else []),
    }


STAGE = Stage(name="mesh", version=VERSION, run=run,
              result=MeshResult, config=("media", "sync"), settings=MeshConfig, after=("crop",),
              items=track.CLIPS, outputs=OUTPUTS, resources=Resources(threads=1, memory_mb=512), prepare=prepare,
              flags=FLAGS)
