"""Shot-cut detection on small frames: a cut is a frame whose content differs sharply from the last.

The score is PySceneDetect's "content" measure: the mean absolute per-pixel change of hue,
saturation and value between consecutive frames (0..255). We compute it here rather than depend on
PySceneDetect because it must run inside our single streaming decode, on frames already scaled down
for the face detector, and it is a few lines of OpenCV.
"""

from __future__ import annotations

import numpy as np

from vtfset.lazy import lazy_module

cv2 = lazy_module("cv2")


class ShotDetector:
    def __init__(self, threshold: float, min_shot_frames: int, width: int = 96):
        self.threshold, self.min_shot_frames, self.width = threshold, min_shot_frames, width
        self._prev: np.ndarray | None = None
        self._since_cut = 0

    def update(self, rgb: np.ndarray) -> tuple[bool, float]:
        """Feed the next grid frame; returns (is this frame the first of a new shot, score)."""
        h, w = rgb.shape[:2]
        small = cv2.resize(rgb, (self.width, max(2, round(h * self.width / w))), interpolation=cv2.INTER_AREA)
        hsv = cv2.cvtColor(small, cv2.COLOR_RGB2HSV).astype(np.int16)
        score = 0.0
        if self._prev is not None:
            score = float(np.abs(hsv - self._prev).mean())
        self._prev = hsv
        self._since_cut += 1
        # A cut needs a shot of at least min_shot_frames before it, so a flash is not two cuts.
        if score >= self.threshold and self._since_cut >= self.min_shot_frames:
            self._since_cut = 0
            return True, score
        return False, score
