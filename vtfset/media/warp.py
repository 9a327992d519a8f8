"""Warping source frames into face crops.

Two paths give the same crop. `warp` takes an RGB frame. `warp_yuv420` warps a decoded 4:2:0 frame's
planes directly (luma at the crop size, each chroma plane at half of it) into the 4:2:0 layout the
H.264 encoder takes: it skips converting every source frame to RGB and every crop back to YUV,
which together cost more than the warp itself (about 4 ms of a 720p frame's 14 ms in the crop
stage), and it keeps the source's own YUV values instead of passing them through RGB and back.
"""

from __future__ import annotations

import numpy as np

from vtfset.lazy import lazy_module

av = lazy_module("av")
cv2 = lazy_module("cv2")

INTERPOLATION = {"linear": "INTER_LINEAR", "cubic": "INTER_CUBIC", "lanczos": "INTER_LANCZOS4"}  # OpenCV's flags

# A 4:2:0 chroma sample i covers luma pixels 2i and 2i+1, so its centre lies at luma 2i + 0.5 (pixel
# centres at integers, as OpenCV's warp counts them); chroma_from_luma is the inverse.
_LUMA_FROM_CHROMA = np.array([[2.0, 0.0, 0.5], [0.0, 2.0, 0.5], [0.0, 0.0, 1.0]])
_CHROMA_FROM_LUMA = np.linalg.inv(_LUMA_FROM_CHROMA)


def warp(image: np.ndarray, m: np.ndarray, size: int, interpolation: str) -> np.ndarray:
    """Warp a frame (H x W x C or one H x W plane) into the size x size crop through the 3x3
    transform m, with replicated borders. Shrinking by more than 2x first halves the frame with an
    area filter (as often as needed), so the interpolation never aliases fine detail."""
    m = m[:2].copy()
    while m[0, 0] < 0.5 and min(image.shape[:2]) >= 4:
        image = cv2.resize(image, (image.shape[1] // 2, image.shape[0] // 2), interpolation=cv2.INTER_AREA)
        # A source pixel centre x maps to (x - 0.5) / 2 in the halved frame.
        m[:, 2] += m[:, :2].sum(axis=1) * 0.5
        m[:, :2] *= 2
    return cv2.warpAffine(image, m, (size, size), flags=getattr(cv2, INTERPOLATION[interpolation]), borderMode=cv2.BORDER_REPLICATE)


def yuv420_planes(frame: av.VideoFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The Y, U and V planes of an upright 8-bit 4:2:0 frame of even size; None for any other frame
    (10-bit, 4:2:2, 4:4:4, a rotated or odd-sized one), which takes the RGB path."""
    w, h = frame.width, frame.height
    if frame.format.name != "yuv420p" or w % 2 or h % 2 or round(frame.rotation / 90) % 4:
        return None
    packed = frame.to_ndarray()  # (h * 3/2) x w: Y, then the U and V planes' values, one after the other
    quarter = (h // 2) * (w // 2)  # one chroma plane (h/2 need not be even: 270 rows give 135)
    chroma = packed[h:].reshape(-1)
    return packed[:h], chroma[:quarter].reshape(h // 2, w // 2), chroma[quarter:2 * quarter].reshape(h // 2, w // 2)


def warp_yuv420(planes: tuple[np.ndarray, np.ndarray, np.ndarray], m: np.ndarray, size: int,
                interpolation: str) -> np.ndarray:
    """The crop of a 4:2:0 frame as a (size * 3/2) x size array for VideoFrame.from_ndarray(...,
    "yuv420p"); m maps source (luma) pixels to crop pixels, as for `warp`; size must be even."""
    y, u, v = planes
    m_chroma = _CHROMA_FROM_LUMA @ m @ _LUMA_FROM_CHROMA
    half = size // 2
    crop_u, crop_v = (warp(p, m_chroma, half, interpolation) for p in (u, v))
    return np.concatenate([warp(y, m, size, interpolation), crop_u.reshape(-1, size), crop_v.reshape(-1, size)])
