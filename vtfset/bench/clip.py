"""The render bench's input: a clip whose truth is known, made here rather than read from a
workspace, so `vtfset bench render` runs anywhere. The stand-in head is rendered with known
coefficients into a crop video, with the crop, encode and smooth stages' files beside it, laid out
as those stages lay them out (the render stage's inputs). The tests of the render stage and the
review page use it too, for the same reason.

The "detected" landmarks are the model's own five points projected through the same camera (plus
a little noise), so a correct render stage measures a small landmark error on it, and a wrong
camera or transform chain measures a large one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vtfset.heads.layout import N_EXPRESSION, N_POSE, N_SHAPE
from vtfset.heads.render import HeadRenderer
from vtfset.heads.standin import Standin, load_standin
from vtfset.heads.standin_detail import N_DETAIL
from vtfset.media.audio import write_wav
from vtfset.media.encode import VideoWriter
from vtfset.synth.scene import sample_light

from ..qa.inputs import ClipFiles
from ..qa.metrics import crop_view, model_landmarks, project


@dataclass(frozen=True)
class KnownClip:
    frames: int = 12
    size: int = 128  # crop side in pixels
    fps: float = 30.0
    sample_rate: int = 16000
    seed: int = 0
    landmark_noise_px: float = 0.5
    face_px: float = 160.0  # face box side in the (imaginary) source frame
    camera_scale: float = 10.5  # DECA's s, as the stand-in encoder finds for crop-stage framing


def _crop224_from_crop(size: int) -> np.ndarray:
    r = 224 / size
    return np.array([[r, 0, 0.5 * r - 0.5], [0, r, 0.5 * r - 0.5], [0, 0, 1]])


def write_known_clip(folder: str | Path, spec: KnownClip = KnownClip(), standin: Standin | None = None,
                     clip_id: str = "known-clip", subject: str | None = None) -> ClipFiles:
    """Write one clip's inputs of the render stage (crop video and arrays, audio, raw and smoothed
    coefficients, as those stages lay them out) into folder; returns them as ClipFiles."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    files = ClipFiles(clip_id, folder / "crop.mp4", folder / "crop.npz", folder / "raw.npz", folder / "smoothed.npz",
                      folder / "audio.wav", subject=subject)
    standin = standin or load_standin()
    head = standin.head
    rng = np.random.default_rng(spec.seed)
    n = spec.frames
    t = np.arange(n) / spec.fps
    pose = np.zeros((n, N_POSE), dtype=np.float32)
    pose[:, 0] = 0.08 * np.sin(2 * np.pi * 0.7 * t)  # pitch
    pose[:, 1] = 0.2 * np.sin(2 * np.pi * 0.4 * t)  # yaw
    pose[:, 3] = 0.12 * (1 + np.sin(2 * np.pi * 2.5 * t))  # jaw opening
    raw_pose = pose + rng.normal(0, 0.01, pose.shape).astype(np.float32)
    coefficients = {
        "shape": np.repeat(rng.normal(0, 0.5, (1, N_SHAPE)), n, 0).astype(np.float32),
        "tex": np.repeat(rng.normal(0, 0.5, (1, 50)), n, 0).astype(np.float32),
        "exp": (0.3 * rng.normal(0, 1, (1, N_EXPRESSION)) * np.sin(2 * np.pi * 1.3 * t)[:, None]).astype(np.float32),
        "pose": pose,
        "cam": np.tile([spec.camera_scale, 0.0, 0.03], (n, 1)).astype(np.float32),
        "light": np.repeat(sample_light(rng).reshape(1, 27), n, 0).astype(np.float32),
        "detail": rng.normal(0, 1, (n, N_DETAIL)).astype(np.float32),
    }
    raw = {**coefficients, "pose": raw_pose}
    m224 = _crop224_from_crop(spec.size)
    # Source -> crop: the face box (a square of face_px) sits where the crop stage frames it.
    side = spec.face_px * 1.25
    scale = spec.size / side
    transform = np.tile(np.array([[scale, 0, 0], [0, scale, 0], [0, 0, 1.0]]), (n, 1, 1))
    transform[:, 0, 2] = (spec.size - 1) / 2 - scale * 400
    transform[:, 1, 2] = (spec.size - 1) / 2 - scale * (300 + 0.12 * spec.face_px)
    box = np.tile([400 - spec.face_px / 2, 300 - spec.face_px / 2, 400 + spec.face_px / 2, 300 + spec.face_px / 2], (n, 1))
    points = project(model_landmarks(head, coefficients), coefficients["cam"], m224)
    detected = points - 0.5 + rng.normal(0, spec.landmark_noise_px, points.shape)  # continuous -> OpenCV centres

    background = np.zeros((spec.size, spec.size, 3), dtype=np.uint8)
    background[..., 1] = np.linspace(60, 140, spec.size, dtype=np.uint8)[None]
    with HeadRenderer(head.faces) as renderer, \
            VideoWriter(files.crop_video, spec.size, spec.size, spec.fps, crf=18, preset="veryfast") as video:
        for k in range(n):
            vertices = head.vertices(coefficients["shape"][k:k + 1], coefficients["exp"][k:k + 1], pose[k:k + 1])[0]
            albedo = standin.albedo.colours(coefficients["tex"][k:k + 1])[0]
            r = renderer.render(vertices, albedo, coefficients["light"][k], crop_view(coefficients["cam"][k], m224, spec.size))
            video.write((background * (1 - r.mask[..., None]) + r.rgb).astype(np.uint8))
    np.savez(files.crop_arrays, transform=transform, landmarks=detected.astype(np.float32),
             box=box.astype(np.float32), frame_index=np.arange(n, dtype=np.int32), time=t)
    samples = round(n / spec.fps * spec.sample_rate)
    tone = 0.2 * np.sin(2 * np.pi * 180 * np.arange(samples) / spec.sample_rate) * (np.arange(samples) % 4000 < 2500)
    write_wav(files.audio, tone.astype(np.float32), spec.sample_rate)
    extra = {"crop224_from_crop": m224, "crop224_from_source": np.einsum("ij,njk->nik", m224, transform)}
    np.savez(files.raw, **raw, **extra)
    np.savez(files.smoothed, **coefficients, **extra, identity_shape=coefficients["shape"][0],
             identity_tex=coefficients["tex"][0])
    return files
