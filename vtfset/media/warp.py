"""Warping source frames into face crops."""

from __future__ import annotations

import cv2
import numpy as np

INTERPOLATION = {"linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC, "lanczos": cv2.INTER_LANCZOS4}


def warp(rgb: np.ndarray, m: np.ndarray, size: int, interpolation: str) -> np.ndarray:
    """Warp a frame into the crop through the 3x3 transform m, with replicated borders. Shrinking by
    more than 2x first halves the frame with an area filter (as often as needed), so the
    interpolation never aliases fine detail."""
    m = m[:2].copy()
    while m[0, 0] < 0.5 and min(rgb.shape[:2]) >= 4:
        rgb = cv2.resize(rgb, (rgb.shape[1] // 2, rgb.shape[0] // 2), interpolation=cv2.INTER_AREA)
        # A source pixel centre x maps to (x - 0.5) / 2 in the halved frame.
        m[:, 2] += m[:, :2].sum(axis=1) * 0.5
        m[:, :2] *= 2
    return cv2.warpAffine(rgb, m, (size, size), flags=INTERPOLATION[interpolation], borderMode=cv2.BORDER_REPLICATE)
