"""Hand-held-like shaky video (test_mesh.py's shake tests): the astronaut video of
vtfset.synth.astronaut moved by a camera shake, a damped random walk with jerks of up to
`max_step` pixels per frame, and where the face truly is in every frame."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from skimage import data

from vtfset.media.encode import VideoWriter
from vtfset.synth.astronaut import FACE_SIDE, AstronautVideo, _camera, audio, frame_at


def write_shaky(path: Path, spec: AstronautVideo, shake: np.ndarray | None) -> np.ndarray:
    """Write the video (H.264 + AAC) and return the face's true centre per frame (source pixels)."""
    photo = data.astronaut()
    phase = np.random.default_rng(spec.seed).uniform(0, 2 * np.pi, 3)
    w, h = spec.size
    times = spec.frame_times()
    centres = []
    with VideoWriter(path, w, h, spec.fps, crf=20, preset="ultrafast", audio_rate=spec.sample_rate) as video:
        for i, t in enumerate(times):
            img = frame_at(spec, float(t), photo, phase)
            dx, dy, zoom = _camera(float(t), phase)
            scale = spec.face_height * h / FACE_SIDE * zoom
            # frame_at puts the photo's point FACE_CENTRE + (dx, dy) at the frame's centre.
            centre = np.array([w / 2 - scale * dx, h / 2 - scale * dy])
            if shake is not None:
                m = np.float32([[1, 0, shake[i, 0]], [0, 1, shake[i, 1]]])
                img = cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                centre = centre + shake[i]
            centres.append(centre)
            video.write(img)
        video.audio(audio(spec))
    return np.asarray(centres)
