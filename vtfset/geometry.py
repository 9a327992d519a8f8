"""Image-space geometry shared by the stages, the benches and the QA renders: face boxes, DECA's crop
squares, the 3x3 transforms between source pixels and crops, and where a DECA camera relative to a
square box puts a point in source pixels.

Pixel convention: OpenCV's, the centre of pixel i at i, except where a function says "continuous"
(pixel i spans [i, i + 1]), which is DECA's and the renderer's.
"""

from __future__ import annotations

import numpy as np

# The DECA encoder's input side.
DECA_INPUT_SIZE = 224


def face_side(boxes: np.ndarray) -> np.ndarray:
    """Mean side of face boxes (..., x0 y0 x1 y1): the face size every threshold is measured in."""
    return ((boxes[..., 2] - boxes[..., 0]) + (boxes[..., 3] - boxes[..., 1])) / 2


def deca_squares(boxes: np.ndarray, scale: float, shift: float, sigma_frames: float = 0.0) -> np.ndarray:
    """Per-frame crop square (cx, cy, side) from face boxes, as DECA's bbox mode: side = mean box side
    x `scale`, centre moved down by `shift` x the mean side; optionally smoothed over time
    (zero-phase Gaussian) so the crop glides instead of shaking with the detector's noise."""
    from scipy.ndimage import gaussian_filter1d  # scipy loads at first use, not with vtfset

    side = face_side(boxes)
    cx = (boxes[:, 0] + boxes[:, 2]) / 2
    cy = (boxes[:, 1] + boxes[:, 3]) / 2 + shift * side
    square = np.stack([cx, cy, side * scale], 1).astype(np.float64)
    if sigma_frames > 0:
        square = gaussian_filter1d(square, sigma_frames, axis=0, mode="nearest")
    return square


def crop_transforms(square: np.ndarray, size: int) -> np.ndarray:
    """3x3 similarity from source pixels to crop pixels for each (cx, cy, side)."""
    s = size / square[:, 2]
    m = np.zeros((len(square), 3, 3))
    m[:, 0, 0] = m[:, 1, 1] = s
    # Pixel centres: source point (cx, cy) lands on the crop's centre, size / 2 - 0.5 in cv2's convention.
    m[:, 0, 2] = (size - 1) / 2 - s * square[:, 0]
    m[:, 1, 2] = (size - 1) / 2 - s * square[:, 1]
    m[:, 2, 2] = 1
    return m


def apply_transforms(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map N x P x 2 points through N x 3 x 3 transforms."""
    return np.einsum("nij,npj->npi", m[:, :2, :2], points) + m[:, None, :2, 2]


def rescale_transform(from_size: int, to_size: int = DECA_INPUT_SIZE) -> np.ndarray:
    """Scaling a square image of from_size to to_size, in OpenCV's pixel-centre convention:
    x' = (x + 0.5) * r - 0.5 (e.g. the 512 crop to DECA's 224 input)."""
    r = to_size / from_size
    return np.array([[r, 0, 0.5 * r - 0.5], [0, r, 0.5 * r - 0.5], [0, 0, 1]])


def crop_squares_of(source_to_crop: np.ndarray, crop_size: int) -> np.ndarray:
    """The crop's square in continuous source pixels (x0, y0, side), per frame, back from the 3x3
    source-to-crop transforms."""
    s = source_to_crop[:, 0, 0]
    x0 = (-0.5 - source_to_crop[:, 0, 2]) / s + 0.5
    y0 = (-0.5 - source_to_crop[:, 1, 2]) / s + 0.5
    return np.stack([x0, y0, crop_size / s], 1)


def camera_to_source_px(cam: np.ndarray, box: np.ndarray, xy: np.ndarray | None = None) -> np.ndarray:
    """Where DECA cameras (N x 3: s, tx, ty) relative to square boxes (N x 3: x0, y0, side, continuous
    source pixels) put model points (N x P x 2 model x, y), in source pixels (N x P x 2; N x 2 for the origin):
    u = x0 + (s (x + tx) + 1) side / 2, v = y0 + (-s (y + ty) + 1) side / 2."""
    points = np.zeros((len(cam), 1, 2)) if xy is None else xy
    s, tx, ty = (c[:, None] for c in cam.T)
    x0, y0, side = (b[:, None] for b in box.T)
    u = x0 + (s * (points[..., 0] + tx) + 1) * side / 2
    v = y0 + (-s * (points[..., 1] + ty) + 1) * side / 2
    out = np.stack([u, v], -1)
    return out[:, 0] if xy is None else out
