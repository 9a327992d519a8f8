"""What the render stage reads for one clip, loaded and checked before anything is drawn.

A missing file, a missing key, arrays whose frame counts disagree or a NaN in the coefficients raise
ClipInputError naming the file, the key and (for values) the first bad frame, so the runner can
fail that clip alone with a reason a person can act on.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

COEFFICIENT_KEYS = ("shape", "tex", "exp", "pose", "cam", "light", "detail")
# The encoder's 224 <- crop transform; encode stage version 1 named it crop224_from_crop512.
ENCODER_TRANSFORM_KEYS = ("crop224_from_crop", "crop224_from_crop512")
CROP_KEYS = ("transform", "landmarks", "box", "frame_index", "time")


class ClipInputError(ValueError):
    """One clip's inputs are missing or unusable. `reason` is a short machine-readable cause."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class ClipFiles:
    """The files of one clip, from the crop, encode, smooth (and optionally track) stages.

    `tracks` is the track stage's tracks.npz and `track` the index of the clip's track in it; with
    them the metrics include detection scores and the share of interpolated frames.
    """

    clip_id: str
    crop_video: Path  # the crop stage's video
    crop_arrays: Path  # its arrays (transform, landmarks, box, frame_index, time)
    raw: Path  # the encode stage's coefficients
    smoothed: Path  # the smooth stage's
    audio: Path | None = None  # the crop stage's audio
    tracks: Path | None = None  # the track stage's tracks
    track: int | None = None
    subject: str | None = None


@dataclass(frozen=True)
class ClipArrays:
    """Everything per frame the metrics and renders need, N frames."""

    transform: np.ndarray  # N x 3 x 3, source pixels -> crop pixels (OpenCV pixel centres)
    landmarks: np.ndarray  # N x 5 x 2, detected, crop pixels (OpenCV pixel centres)
    box: np.ndarray  # N x 4, detected face box in source pixels
    frame_index: np.ndarray  # N, source frame grid index
    time: np.ndarray  # N, seconds in the source
    raw: dict[str, np.ndarray]  # the encoder's coefficients
    smoothed: dict[str, np.ndarray]  # the smooth stage's, with the clip identity as shape and tex
    crop224_from_crop: np.ndarray  # 3 x 3, OpenCV pixel centres (the crop is 512 in the recipe)
    scores: np.ndarray | None  # N detector scores, when the tracks are given
    detected: np.ndarray | None  # N bools: False where the tracker interpolated

    def __len__(self) -> int:
        return len(self.frame_index)


def _need(path: Path | None, what: str) -> Path:
    if path is None or not Path(path).is_file():
        raise ClipInputError("missing_input", f"{path}: no such file (the clip's {what})")
    return Path(path)


def _read_npz(path: Path, keys: tuple[str, ...], what: str) -> dict[str, np.ndarray]:
    _need(path, what)
    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise ClipInputError("bad_input", f"{path}: not a readable npz ({e})") from None
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise ClipInputError("bad_input", f"{path}: no {', '.join(missing)} array (the {what} "
                                          f"should hold {', '.join(keys)})")
    return arrays


def _check_finite(path: Path, arrays: dict[str, np.ndarray], keys: tuple[str, ...]) -> None:
    for key in keys:
        values = arrays[key].reshape(len(arrays[key]), -1)
        bad = ~np.isfinite(values).all(axis=1)
        if bad.any():
            raise ClipInputError("non_finite", f"{path}: {key} is NaN or infinite at frame {int(np.flatnonzero(bad)[0])} "
                                               f"({int(bad.sum())} of {len(bad)} frames)")


def load_clip(files: ClipFiles) -> ClipArrays:
    """Read and check one clip's arrays; raises ClipInputError naming the file at fault."""
    _need(files.crop_video, "crop video")
    crop = _read_npz(files.crop_arrays, CROP_KEYS, "crop arrays")
    raw = _read_npz(files.raw, COEFFICIENT_KEYS, "raw coefficients")
    transform_key = next((k for k in ENCODER_TRANSFORM_KEYS if k in raw), None)
    if transform_key is None:
        raise ClipInputError("bad_input", f"{files.raw}: no {' or '.join(ENCODER_TRANSFORM_KEYS)} array (the "
                                          f"encoder's 224 <- crop transform)")
    smoothed = _read_npz(files.smoothed, COEFFICIENT_KEYS, "smoothed coefficients")
    n = len(crop["frame_index"])
    if n == 0:
        raise ClipInputError("empty_clip", f"{files.crop_arrays}: no frames")
    for path, arrays, keys in ((files.crop_arrays, crop, CROP_KEYS), (files.raw, raw, COEFFICIENT_KEYS),
                               (files.smoothed, smoothed, COEFFICIENT_KEYS)):
        for key in keys:
            if len(arrays[key]) != n:
                raise ClipInputError("frame_count_mismatch", f"{path}: {key} has {len(arrays[key])} frames, "
                                                             f"{files.crop_arrays} has {n}")
    _check_finite(files.raw, raw, COEFFICIENT_KEYS)
    _check_finite(files.smoothed, smoothed, COEFFICIENT_KEYS)
    _check_finite(files.crop_arrays, crop, ("transform", "landmarks", "box"))
    scores = detected = None
    if files.tracks is not None:
        scores, detected = _track_frames(files, crop["frame_index"])
    return ClipArrays(crop["transform"].astype(np.float64), crop["landmarks"].astype(np.float64),
                      crop["box"].astype(np.float64), crop["frame_index"], crop["time"].astype(np.float64),
                      {k: raw[k] for k in COEFFICIENT_KEYS}, {k: smoothed[k] for k in COEFFICIENT_KEYS},
                      np.asarray(raw[transform_key], dtype=np.float64), scores, detected)


def _track_frames(files: ClipFiles, frame_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The clip's frames of its track: scores and detected flags, matched by source frame index."""
    if files.track is None:
        raise ClipInputError("bad_input", f"{files.tracks}: tracks given without the clip's track index")
    t = f"t{files.track}"
    arrays = _read_npz(files.tracks, (f"{t}_frames", f"{t}_scores", f"{t}_detected"), "tracks")
    position = np.searchsorted(arrays[f"{t}_frames"], frame_index)
    inside = position < len(arrays[f"{t}_frames"])
    if not inside.all() or not (arrays[f"{t}_frames"][position] == frame_index).all():
        raise ClipInputError("bad_input", f"{files.tracks}: track {files.track} does not cover the clip's "
                                          f"frames {int(frame_index[0])}..{int(frame_index[-1])}")
    return arrays[f"{t}_scores"][position].astype(np.float64), arrays[f"{t}_detected"][position].astype(bool)
