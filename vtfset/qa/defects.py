"""Injected defects: a good talking-head video made bad in one known way, to check that each QA
flag still catches what it is for (`vtfset qa defects`, tests/test_qa_defects.py, docs/qa-guide.md).

Every defect is sized by the face, so it means the same on a 100 px and a 400 px face:
- blur: a Gaussian blur of sigma = 3% of the face side over the whole video (a soft, out-of-focus face);
- frozen: the picture stops for half a second at 40% of the video while the audio goes on;
- shake: a hand-held camera, a random walk of 2% of the face side per frame with jerks of 8%;
- occluded_mouth: the mouth covered by a palm (the skin's colour, shaded, with a fine grain);
- second_face: a copy of the face at 0.8x beside it (a second person in the picture), the frame
  widened where the face leaves no room;
- still: the first frame held over the whole audio (a photograph over speech).
The audio-timing defects (audio 200 ms late or early, another clip's audio) need no new video:
`vtfset qa sync-model` measures them on the audio features (docs/media.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np

from ..media.encode import VideoWriter
from ..media.decode import to_rgb

KINDS = ("blur", "frozen", "shake", "occluded_mouth", "second_face", "still")
BLUR_SIGMA = 0.03  # face sides
FROZEN_AT, FROZEN_S = 0.4, 0.5  # where (share of the video) and how long the picture stops
SHAKE_STEP, SHAKE_JERK, SHAKE_MAX = 0.02, 0.08, 0.12  # face sides per frame
SECOND_FACE_SCALE = 0.8
DETECT_EVERY = 5  # frames between detections when a defect needs the face; boxes interpolated between
CRF = 18


@dataclass(frozen=True)
class Video:
    frames: list[np.ndarray]  # upright RGB
    fps: Fraction
    audio: np.ndarray  # mono float32
    sample_rate: int


def read_video(path: str | Path) -> Video:
    with av.open(str(path)) as c:
        stream = c.streams.video[0]
        fps = stream.average_rate or stream.guessed_rate or Fraction(30)
        frames = [to_rgb(f)[0] for f in c.decode(stream)]
    return Video(frames, Fraction(fps), *read_audio(path))


def read_audio(path: str | Path) -> tuple[np.ndarray, int]:
    """A video's audio as mono float32 and its rate."""
    with av.open(str(path)) as c:
        if not c.streams.audio:
            raise ValueError(f"{path}: no audio stream (a defect video keeps the clip's own audio)")
        stream = c.streams.audio[0]
        mono = av.AudioResampler(format="flt", layout="mono", rate=stream.rate)
        chunks = [out.to_ndarray().reshape(-1) for f in c.decode(stream) for out in mono.resample(f)]
        chunks += [out.to_ndarray().reshape(-1) for out in mono.resample(None)]
        return np.concatenate(chunks).astype(np.float32), stream.rate


def write_video(path: str | Path, video: Video) -> Path:
    h, w = video.frames[0].shape[:2]
    with VideoWriter(path, w - w % 2, h - h % 2, video.fps, crf=CRF, preset="veryfast",
                     audio_rate=video.sample_rate) as out:
        for img in video.frames:
            out.write(img[:h - h % 2, :w - w % 2])
        out.audio(video.audio)
    return Path(path)


def faces(frames: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The largest face's box (N x 4) and five landmarks (N x 5 x 2) in every frame, detected on
    every DETECT_EVERY-th frame and interpolated between."""
    from ..face.retinaface import RetinaFace

    detector = RetinaFace(0.5, 0.4, threads=1)
    at, boxes, marks = [], [], []
    for i in range(0, len(frames), DETECT_EVERY):
        found = detector.detect(frames[i])
        if found:
            best = max(found, key=lambda f: f.side)
            at.append(i)
            boxes.append(best.box)
            marks.append(best.landmarks.reshape(-1))
    if not at:
        raise ValueError("no face found in the video")
    grid = np.arange(len(frames))

    def interp(values: list[np.ndarray]) -> np.ndarray:
        v = np.asarray(values, dtype=np.float64)
        return np.stack([np.interp(grid, at, v[:, j]) for j in range(v.shape[1])], 1)

    return interp(boxes), interp(marks).reshape(-1, 5, 2)


def side(box: np.ndarray) -> float:
    return float((box[2] - box[0] + box[3] - box[1]) / 2)


def shake_path(n: int, seed: int, step: float, jerk: float, max_step: float) -> np.ndarray:
    """N x 2 camera offsets: a random walk (std `step` px a frame) pulled back to the centre, with
    a jerk of `jerk` px in a random direction on about one frame in ten, each step at most `max_step`."""
    rng = np.random.default_rng(seed)
    pos, out = np.zeros(2), []
    for _ in range(n):
        move = rng.normal(0, step, 2) - 0.15 * pos
        if rng.random() < 0.1:
            angle = rng.uniform(0, 2 * np.pi)
            move += jerk * np.array([np.cos(angle), np.sin(angle)])
        length = np.linalg.norm(move)
        if length > max_step:
            move *= max_step / length
        pos = pos + move
        out.append(pos.copy())
    return np.asarray(out)


def shifted_frame(img: np.ndarray, offset: np.ndarray) -> np.ndarray:
    m = np.float32([[1, 0, offset[0]], [0, 1, offset[1]]])
    return cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)


def _occlude(img: np.ndarray, box: np.ndarray, marks: np.ndarray, seed: int) -> np.ndarray:
    """The mouth covered by a palm: a patch of the skin's colour (the median about the nose tip),
    shaded top to bottom and with a fine grain, from below the nose to above the chin."""
    s = side(box)
    mouth = marks[3:5].mean(0)
    h, w = img.shape[:2]
    x0, x1 = max(0, int(mouth[0] - 0.3 * s)), min(w, int(mouth[0] + 0.3 * s))
    y0, y1 = max(0, int(mouth[1] - 0.15 * s)), min(h, int(mouth[1] + 0.2 * s))
    if x1 <= x0 or y1 <= y0:
        return img
    nose, r = marks[2], max(2, int(0.05 * s))
    skin = np.median(img[max(0, int(nose[1]) - r):int(nose[1]) + r, max(0, int(nose[0]) - r):int(nose[0]) + r]
                     .reshape(-1, 3), axis=0)
    shade = np.linspace(1.05, 0.9, y1 - y0)[:, None, None]
    grain = cv2.GaussianBlur(np.random.default_rng(seed).normal(0, 6, (y1 - y0, x1 - x0)).astype(np.float32),
                             (0, 0), 1.0)[..., None]
    out = img.copy()
    out[y0:y1, x0:x1] = np.clip(skin * shade + grain, 0, 255).astype(np.uint8)
    return out


def _lacking(box: np.ndarray, w: int) -> float:
    """How many pixels short the wider side of the face is of a whole copy (and its gap)."""
    s, cx = side(box), (box[0] + box[2]) / 2
    room = max(w - (cx + 0.65 * s), cx - 0.65 * s)
    return (SECOND_FACE_SCALE * 1.3 + 0.05) * s - room


def _paste_second(img: np.ndarray, box: np.ndarray, width: int) -> np.ndarray:
    """The frame widened to `width` on the side with more room (its edge pixels repeated), and a
    copy of the face (1.3 boxes) at SECOND_FACE_SCALE there, beside the face and never over it."""
    h, w = img.shape[:2]
    s = side(box)
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    half = 0.65 * s
    a, b = int(max(0, cy - half)), int(min(h, cy + half))
    c, d = int(max(0, cx - half)), int(min(w, cx + half))
    small = cv2.resize(img[a:b, c:d], (max(2, round((d - c) * SECOND_FACE_SCALE)),
                                       max(2, round((b - a) * SECOND_FACE_SCALE))), interpolation=cv2.INTER_AREA)
    sh, sw = small.shape[:2]
    right = w - d >= c
    pad = width - w
    out = cv2.copyMakeBorder(img, 0, 0, 0 if right else pad, pad if right else 0, cv2.BORDER_REPLICATE)
    x = d + int(0.05 * s) if right else pad + c - int(0.05 * s) - sw
    x = int(np.clip(x, 0, width - sw))
    y = int(np.clip(cy - sh / 2, 0, max(0, h - sh)))
    out[y:y + sh, x:x + sw] = small[:h - y]
    return out


NEEDS_FACES = ("blur", "shake", "occluded_mouth", "second_face")


def inject(video: Video, kind: str, seed: int = 0, located: tuple[np.ndarray, np.ndarray] | None = None) -> Video:
    """`video` with one defect of KINDS; `located` is `faces(video.frames)` when already found."""
    frames = video.frames
    if kind == "still":
        out = [frames[0]] * len(frames)
    elif kind == "frozen":
        at, hold = int(FROZEN_AT * len(frames)), max(2, round(FROZEN_S * float(video.fps)))
        out = frames[:at] + [frames[at]] * hold + frames[at + hold:]
        out = out[:len(frames)]
    else:
        if kind not in NEEDS_FACES:
            raise ValueError(f"unknown defect {kind!r}: expected one of {', '.join(KINDS)}")
        boxes, marks = located or faces(frames)
        s = float(np.median([side(b) for b in boxes]))
        if kind == "blur":
            out = [cv2.GaussianBlur(f, (0, 0), BLUR_SIGMA * s) for f in frames]
        elif kind == "shake":
            path = shake_path(len(frames), seed, SHAKE_STEP * s, SHAKE_JERK * s, SHAKE_MAX * s)
            out = [shifted_frame(f, p) for f, p in zip(frames, path)]
        elif kind == "occluded_mouth":
            out = [_occlude(f, b, m, seed + i) for i, (f, b, m) in enumerate(zip(frames, boxes, marks))]
        else:
            # Room for the copy beside the face on every frame: the frame is widened by as much as
            # the face ever lacks, so the copy is whole wherever the face stands.
            w = frames[0].shape[1]
            width = w + max(0, int(np.ceil(max(_lacking(b, w) for b in boxes)))) + 2
            width += width % 2
            out = [_paste_second(f, b, width) for f, b in zip(frames, boxes)]
    return Video(out, video.fps, video.audio, video.sample_rate)
