"""Clip segmentation: the frames of a track where the face is usable, cut into clips of the
recipe's length (the paper's "sentences"), with every frame not in a clip counted by its reason."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

# Why a frame is in no clip, in the order they are tested.
NO_FACE, NOT_DOMINANT, SMALL_FACE, LOW_SCORE, SHORT_RUN = "no_face", "not_dominant", "small_face", "low_score", "short_run"
TIMESTAMP_GAP = "timestamp_gap"  # a frame repeated further into a gap of the source's timestamps than allowed


@dataclass(frozen=True)
class SegmentRules:
    min_face_px: float
    min_score: float
    min_frames: int
    max_frames: int


def usable_runs(sides: np.ndarray, scores: np.ndarray, rules: SegmentRules) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Per-frame reason code ('' = usable) and the [start, stop) runs of usable frames (track-relative)."""
    reason = np.full(len(sides), "", dtype=object)
    reason[scores < rules.min_score] = LOW_SCORE
    reason[sides < rules.min_face_px] = SMALL_FACE
    ok = reason == ""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(np.int8), [0]])))
    return reason, list(zip(edges[::2].tolist(), edges[1::2].tolist()))


def split_run(start: int, stop: int, rules: SegmentRules) -> list[tuple[int, int]]:
    """A usable run as clips no longer than max_frames, of equal length, or nothing if too short."""
    n = stop - start
    if n < rules.min_frames:
        return []
    pieces = -(-n // rules.max_frames)
    bounds = np.linspace(start, stop, pieces + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]


def count_drops(n_frames: int, clips: list[tuple[int, int]], labels: np.ndarray) -> Counter:
    """Frames in no clip, by reason; `labels` holds each frame's reason ('' when no other applies)."""
    in_clip = np.zeros(n_frames, bool)
    for a, b in clips:
        in_clip[a:b] = True
    drops = Counter()
    for lab in labels[~in_clip]:
        drops[lab or SHORT_RUN] += 1
    return drops
