"""Where a head lands in an image and how it is lit, without any renderer: DECA's orthographic
camera as a View (crop or source frame), vertex normals and spherical-harmonics shading.

These are the maths the QA metrics, the fit and the synthetic corpus share; vtfset/heads/render.py
rasterises with them (and loads pyrender and EGL, which a query or a metric never needs). Light
convention: `light` is 9 x 3 (or 27 values, band-major) in DECA's band order
(1, x, y, z, xy, xz, yz, x^2 - y^2, 3z^2 - 1) and normalisation, evaluated on normals in the crop
camera's frame: x right, y down, z away from the viewer (the model's (x, -y, -z)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

N_SH_BANDS = 9
# Irradiance factors of the 9 real SH bands (Ramamoorthi and Hanrahan 2001), in DECA's order.
_SH_FACTORS = np.array([
    1 / np.sqrt(4 * np.pi),
    *(3 * [(2 * np.pi / 3) * np.sqrt(3 / (4 * np.pi))]),
    *(3 * [(np.pi / 4) * 3 * np.sqrt(5 / (12 * np.pi))]),
    (np.pi / 4) * (3 / 2) * np.sqrt(5 / (12 * np.pi)),
    (np.pi / 4) * (1 / 2) * np.sqrt(5 / (4 * np.pi)),
])
# Depth is orthographic too: model z in [-DEPTH_RANGE, DEPTH_RANGE] metres maps onto the depth buffer.
DEPTH_RANGE = 1.0
# A plain ambient light: shading 1 everywhere (band 0 only).
AMBIENT_LIGHT = np.concatenate([np.full((1, 3), 1 / _SH_FACTORS[0]), np.zeros((N_SH_BANDS - 1, 3))])


@dataclass(frozen=True, eq=False)
class View:
    """Where model points land in an image: pixel = linear @ (x, y) + offset, orthographically.

    Pixels are continuous: (0, 0) is the image's top-left corner, (width, height) its bottom-right.
    """

    linear: np.ndarray  # 2 x 2
    offset: np.ndarray  # 2
    width: int
    height: int

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixel positions (... x 2) of model points (... x 3)."""
        return np.asarray(points)[..., :2] @ self.linear.T + self.offset


def crop_view(cam: np.ndarray, size: int) -> View:
    """DECA's camera (s, tx, ty) into a size x size crop (vtfset.heads.camera's mapping)."""
    s, tx, ty = (float(v) for v in np.asarray(cam).reshape(3))
    half = size / 2
    return View(linear=np.array([[s * half, 0.0], [0.0, -s * half]]),
                offset=np.array([(s * tx + 1) * half, (1 - s * ty) * half]), width=size, height=size)


def frame_view(cam: np.ndarray, crop_to_frame: np.ndarray, crop_size: float, frame_size: tuple[int, int]) -> View:
    """The camera of a crop, in the frame the crop came from.

    crop_to_frame is the 3 x 3 affine transform taking crop pixels (of a crop_size crop) to frame
    pixels; frame_size is (width, height).
    """
    matrix = np.asarray(crop_to_frame, dtype=np.float64)
    if matrix.shape != (3, 3) or not np.allclose(matrix[2], [0, 0, 1]):
        raise ValueError(f"crop_to_frame must be a 3 x 3 affine transform (last row 0 0 1), got {matrix.tolist()}")
    crop = crop_view(cam, 1)  # crop coordinates scaled to a unit crop, then to crop_size pixels
    linear = matrix[:2, :2] @ (crop.linear * crop_size)
    offset = matrix[:2, :2] @ (crop.offset * crop_size) + matrix[:2, 2]
    return View(linear=linear, offset=offset, width=int(frame_size[0]), height=int(frame_size[1]))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit normals (V x 3) as the area-weighted mean of the faces around each vertex."""
    corners = vertices[faces]
    face_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], face_normals)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-20)


def sh_shading(normals: np.ndarray, light: np.ndarray) -> np.ndarray:
    """Irradiance (P x 3) at unit normals (P x 3, crop camera frame) under SH light (9 x 3 or 27)."""
    light = np.asarray(light, dtype=np.float64).reshape(N_SH_BANDS, 3)
    x, y, z = normals[:, 0], normals[:, 1], normals[:, 2]
    bands = np.stack([np.ones_like(x), x, y, z, x * y, x * z, y * z, x * x - y * y, 3 * z * z - 1], 1)
    return (bands * _SH_FACTORS) @ light


def shade(vertices: np.ndarray, faces: np.ndarray, albedo: np.ndarray, light: np.ndarray) -> np.ndarray:
    """Per-vertex colours (V x 3, in [0, 1]): albedo times SH shading of the model-space vertices."""
    normals = vertex_normals(vertices, faces) * np.array([1.0, -1.0, -1.0])  # model -> crop camera frame
    return np.clip(albedo * sh_shading(normals, light), 0.0, 1.0)
