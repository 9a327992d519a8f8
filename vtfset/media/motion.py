"""Camera shake: per-frame camera motion for the tracker, and a crop path that follows it.

Hand-held footage shakes by tens of pixels from one frame to the next, while the detector runs on
every stride-th frame and the crop box was smoothed over 0.2 s: the face then jumps about inside
the crop. Two parts fix that:

- `CameraMotion`: the global translation between consecutive frames by phase correlation
  (OpenCV's `phaseCorrelate`, with a Hann window) on a small grey copy of the detector's frame,
  about 0.2 ms a frame. The tracker's boxes between two detections are interpolated linearly; the
  camera's own path between them is not linear under shake, so its deviation from the straight line
  between the two detections is added to the interpolated boxes (`follow_camera`). On a steady
  camera that deviation is ~0 and nothing changes.
- `follow_smooth`: the crop path smoothed with a Gaussian whose width falls where the box moves
  fast and jerkily (its high-frequency motion, in crop sides, above `follow` shrinks sigma), so the
  crop follows shake and still glides on steady footage.
"""

from __future__ import annotations

import numpy as np

from vtfset.lazy import lazy_module

cv2 = lazy_module("cv2")

WIDTH = 160  # pixels of the grey copy phase correlation runs on
MIN_RESPONSE = 0.05  # a weaker phase-correlation peak (a cut, a blank frame) counts as no motion
LEVELS = 7  # sigma halves from the base this many times before reaching the unsmoothed path


class CameraMotion:
    """Feed frames in order; each call returns the camera's (dx, dy) since the previous frame, in
    the fed image's pixels (content moving right is +x)."""

    def __init__(self, width: int = WIDTH):
        self.width = width
        self._prev: np.ndarray | None = None
        self._window: np.ndarray | None = None

    def reset(self) -> None:
        self._prev = None

    def update(self, rgb: np.ndarray) -> tuple[float, float]:
        h, w = rgb.shape[:2]
        scale = self.width / w
        small = cv2.resize(rgb, (self.width, max(8, round(h * scale))), interpolation=cv2.INTER_AREA)
        grey = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY).astype(np.float32)
        if self._window is None or self._window.shape != grey.shape:
            self._window = cv2.createHanningWindow(grey.shape[::-1], cv2.CV_32F)
            self._prev = None
        prev, self._prev = self._prev, grey
        if prev is None:
            return 0.0, 0.0
        (dx, dy), response = cv2.phaseCorrelate(prev, grey, self._window)
        if response < MIN_RESPONSE:
            return 0.0, 0.0
        return dx / scale, dy / scale


def off_line(path: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """N x 2 cumulative camera path minus its straight line between the anchor frames (bool mask of
    the frames the detector measured): what linear interpolation between detections misses."""
    idx = np.arange(len(path))
    where = np.flatnonzero(anchors)
    if len(where) == 0:
        return np.zeros_like(path)
    line = np.stack([np.interp(idx, where, path[where, j]) for j in range(path.shape[1])], 1)
    return path - line


def follow_smooth(square: np.ndarray, sigma_frames: float, follow: float) -> np.ndarray:
    """Smooth N x 3 (cx, cy, side) over time with a per-frame Gaussian: `sigma_frames` where the
    centre's high-frequency motion m (its distance from the smoothed path in crop sides, itself
    averaged over sigma) is below `follow`, narrower as it grows past it: sigma / (1 + (m /
    follow)^4). The fourth power makes it a switch: on the steady astronaut video m is ~0.008 (the
    detector's noise and the interpolation's corners), under hand-held shake ~0.03, and the default
    0.012 keeps ~85% of sigma on the first and ~3% on the second. follow <= 0: the plain Gaussian."""
    from scipy.ndimage import gaussian_filter1d

    square = np.asarray(square, dtype=np.float64)
    if sigma_frames <= 0 or len(square) < 3:
        return square.copy()
    base = gaussian_filter1d(square, sigma_frames, axis=0, mode="nearest")
    if follow <= 0:
        return base
    wander = np.linalg.norm(square[:, :2] - base[:, :2], axis=1) / np.maximum(square[:, 2], 1e-6)
    level = gaussian_filter1d(wander, sigma_frames, mode="nearest")
    sigma = sigma_frames / (1 + (level / follow) ** 4)
    # Blend precomputed levels (sigma, sigma/2, ..., then none) by log2 of each frame's sigma.
    sigmas = [sigma_frames / 2 ** k for k in range(LEVELS)]
    paths = [base] + [gaussian_filter1d(square, s, axis=0, mode="nearest") for s in sigmas[1:]] + [square]
    pos = np.clip(np.log2(sigma_frames / np.maximum(sigma, 1e-9)), 0, LEVELS)  # 0 = base ... LEVELS = raw
    lo = np.floor(pos).astype(int)
    hi = np.minimum(lo + 1, LEVELS)
    t = (pos - lo)[:, None]
    stack = np.stack(paths)  # (LEVELS + 1) x N x 3
    n = np.arange(len(square))
    return (1 - t) * stack[lo, n] + t * stack[hi, n]
