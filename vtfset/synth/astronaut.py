"""Talking-head-like test videos from scikit-image's bundled astronaut photograph (a real face).

The photograph is panned and zoomed over time, so a face tracker sees a moving, scaling face, with a
tone (syllable-like loudness) or a chirp (for timing checks) as audio. Options make the awkward cases
of in-the-wild video: a cut to a second shot, a second smaller face, rotation metadata, variable
frame rate, odd frame rates, no audio. The tests build their media with it; it carries no ground
truth beyond the camera path it was made with.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
from skimage import data

from ..media.encode import VideoWriter

FACE_CENTRE_XY = (225.0, 117.0)  # the astronaut's face box centre in the 512x512 photograph
FACE_SIDE = 108.0  # its mean box side there (RetinaFace)
TIME_BASE = Fraction(1, 90000)  # fine enough for any frame rate and for variable-rate timestamps
CHIRP_HZ = (200.0, 2000.0)  # start and end frequency over the whole video


@dataclass(frozen=True)
class AstronautVideo:
    seconds: float = 4.0
    fps: float = 30.0
    size: tuple[int, int] = (640, 360)  # width, height as displayed
    face_height: float = 0.4  # face box side as a fraction of the frame height
    sample_rate: int = 44100
    audio: str = "tone"  # "tone", "chirp" or "none"
    tone_hz: float = 220.0
    seed: int = 0
    cut_at: float | None = None  # from this time on, a second shot: the photo mirrored and framed closer
    second_face: bool = False  # a second copy of the face at half size, on the right
    rotation: int = 0  # display rotation (degrees, counter-clockwise); pixels are stored turned
    variable_rate: bool = False  # frame durations drawn between 0.5 and 1.5 nominal frames
    gap: tuple[float, float] | None = None  # no frames in [start, end): a hole in the timestamps
    audio_seconds: float | None = None  # audio shorter than the video (None: as long)

    def frame_times(self) -> np.ndarray:
        if not self.variable_rate:
            t = np.arange(int(round(self.seconds * self.fps))) / self.fps
        else:
            rng = np.random.default_rng(self.seed + 1000)
            steps = rng.uniform(0.5, 1.5, int(self.seconds * self.fps * 2)) / self.fps
            t = np.concatenate([[0.0], np.cumsum(steps)])
            t = t[t < self.seconds]
        if self.gap is not None:
            t = t[(t < self.gap[0]) | (t >= self.gap[1])]
        return t


def _camera(t: float, phase: np.ndarray) -> tuple[float, float, float]:
    """Face centre offset (x, y) in photo pixels and zoom, smooth in time."""
    return (25 * np.sin(2 * np.pi * 0.23 * t + phase[0]), 12 * np.sin(2 * np.pi * 0.31 * t + phase[1]),
            1.0 + 0.2 * np.sin(2 * np.pi * 0.17 * t + phase[2]))


def _warp(photo: np.ndarray, centre: tuple[float, float], scale: float, at: tuple[float, float],
          size: tuple[int, int]) -> np.ndarray:
    m = np.array([[scale, 0, at[0] - scale * centre[0]], [0, scale, at[1] - scale * centre[1]]])
    return cv2.warpAffine(photo, m, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def frame_at(spec: AstronautVideo, t: float, photo: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """The upright RGB frame shown at time t."""
    w, h = spec.size
    dx, dy, zoom = _camera(t, phase)
    scale = spec.face_height * h / FACE_SIDE * zoom
    source, centre = photo, (FACE_CENTRE_XY[0] + dx, FACE_CENTRE_XY[1] + dy)
    if spec.cut_at is not None and t >= spec.cut_at:
        source, centre, scale = photo[:, ::-1], (photo.shape[1] - centre[0], centre[1]), scale * 1.3
    img = _warp(source, centre, scale, (w * (0.35 if spec.second_face else 0.5), h / 2), (w, h))
    if spec.second_face:
        small = _warp(photo, FACE_CENTRE_XY, scale * 0.5, (FACE_SIDE * scale * 0.5, FACE_SIDE * scale * 0.5),
                      (int(2 * FACE_SIDE * scale * 0.5),) * 2)
        y0, x0 = int(h / 2 - small.shape[0] / 2), int(w * 0.8 - small.shape[1] / 2)
        img[y0:y0 + small.shape[0], x0:x0 + small.shape[1]] = small
    return img


def frames(spec: AstronautVideo) -> Iterator[tuple[float, np.ndarray]]:
    """(time, upright RGB frame) one at a time."""
    photo = data.astronaut()
    phase = np.random.default_rng(spec.seed).uniform(0, 2 * np.pi, 3)
    for t in spec.frame_times():
        yield float(t), frame_at(spec, float(t), photo, phase)


def chirp_phase(t: np.ndarray, seconds: float) -> np.ndarray:
    f0, f1 = CHIRP_HZ
    return 2 * np.pi * (f0 * t + 0.5 * (f1 - f0) / seconds * t ** 2)


def audio(spec: AstronautVideo) -> np.ndarray:
    """Mono float32 audio: a tone whose loudness rises and falls like syllables, or a linear chirp."""
    seconds = spec.seconds if spec.audio_seconds is None else spec.audio_seconds
    t = np.arange(int(round(seconds * spec.sample_rate))) / spec.sample_rate
    if spec.audio == "chirp":
        return (0.3 * np.sin(chirp_phase(t, spec.seconds))).astype(np.float32)
    envelope = 0.5 * (1 - np.cos(2 * np.pi * 4.0 * t)) * (0.6 + 0.4 * np.sin(2 * np.pi * 0.5 * t))
    return (0.3 * envelope * np.sin(2 * np.pi * spec.tone_hz * t)).astype(np.float32)


def write_video(path: str | Path, spec: AstronautVideo = AstronautVideo()) -> Path:
    """Encode the frames as H.264 (and the audio as AAC) into an MP4."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    turns = round(spec.rotation / 90) % 4
    w, h = spec.size if turns % 2 == 0 else spec.size[::-1]
    with VideoWriter(path, w, h, spec.fps, crf=20, preset="veryfast", time_base=TIME_BASE, rotation=spec.rotation,
                     audio_rate=spec.sample_rate if spec.audio != "none" else None) as video:
        for t, img in frames(spec):
            # Stored turned clockwise so that the player's counter-clockwise display rotation makes it upright.
            video.write(np.rot90(img, k=-turns), pts=round(t / TIME_BASE))
        if spec.audio != "none":
            video.audio(audio(spec))
    return path
