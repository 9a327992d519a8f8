"""Picture checks of one clip that no face model measures: a blurred face, a frozen picture, a
shaking camera. Each is a number per clip; its stage compares it with a threshold and flags the clip.

All three are judged relative to the face, so a 100 px face and a 400 px face read alike:
- blur: Crete et al.'s no-reference blur ("The blur effect", SPIE 2007; scikit-image's
  `blur_effect`, 0 sharp to 1 blurred) of the face box scaled to a fixed side. At the source's own
  scale a large face would look sharper than a small one with the same blur in face sizes.
- frozen: the longest span of source time over which the face does not change (the mean absolute
  difference of a small grey face patch between consecutive source frames stays under a few grey
  levels' tenths). A frame repeated by the 30 fps grid is the same source frame and does not count.
- camera shake: the mean length of the second difference of the camera's path (phase correlation,
  vtfset/media/motion.py) over the clip's distinct source frames, in face sizes. A steady camera or
  a smooth pan is near 0; a hand-held jerk is not.
"""

from __future__ import annotations

import numpy as np

from vtfset.lazy import lazy_module

cv2 = lazy_module("cv2")

FROZEN_PATCH_PX = 64  # side of the grey face patch consecutive frames are compared on


def face_patch(grey: np.ndarray, box: np.ndarray, side: int) -> np.ndarray:
    """The square of the face box's mean side about its centre, scaled so that side is `side` px."""
    x0, y0, x1, y1 = (float(v) for v in box)
    half = ((x1 - x0) + (y1 - y0)) / 4
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    h, w = grey.shape
    a, b = int(np.clip(cy - half, 0, h - 1)), int(np.clip(cy + half, 1, h))
    c, d = int(np.clip(cx - half, 0, w - 1)), int(np.clip(cx + half, 1, w))
    patch = grey[a:max(b, a + 1), c:max(d, c + 1)]
    scale = side / max(2 * half, 1.0)
    size = (max(8, round(patch.shape[1] * scale)), max(8, round(patch.shape[0] * scale)))
    return cv2.resize(patch, size, interpolation=cv2.INTER_AREA).astype(np.float32)


def blur(grey: np.ndarray, box: np.ndarray, face_px: int) -> float:
    """Crete's blur of the face, scaled to `face_px`: about 0.35-0.6 for sharp real faces at 96 px."""
    from skimage.measure import blur_effect

    return float(blur_effect(face_patch(grey, box, face_px)))


class FrozenSpan:
    """Feed the clip's distinct source frames in order; `longest_s` is the longest span of source
    time over which the face patch changed by less than `max_change` grey levels per frame.

    Both frames of a pair are cut by the newer frame's box: the tracker's box moves between
    detections even while the picture stands still."""

    def __init__(self, max_change: float):
        self.max_change = max_change
        self._prev: np.ndarray | None = None
        self._since: float | None = None  # source time the current unchanging run began
        self.longest_s = 0.0

    def update(self, grey: np.ndarray, box: np.ndarray, time: float) -> None:
        prev, self._prev = self._prev, grey
        if prev is None or prev.shape != grey.shape or float(np.abs(
                face_patch(grey, box, FROZEN_PATCH_PX) - face_patch(prev, box, FROZEN_PATCH_PX)).mean()) >= self.max_change:
            self._since = time
            return
        self.longest_s = max(self.longest_s, time - self._since)


def camera_shake(path: np.ndarray, face_side: float) -> float:
    """Mean second-difference length of an N x 2 camera path (source pixels, one row per distinct
    source frame) over the face side."""
    if len(path) < 3 or face_side <= 0:
        return 0.0
    return float(np.linalg.norm(np.diff(path, 2, axis=0), axis=1).mean() / face_side)
