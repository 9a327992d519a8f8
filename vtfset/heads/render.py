"""Render a head mesh with albedo and spherical-harmonics light into a DECA camera, offscreen.

pyrender has no SH lighting, so the shading is computed here per vertex (albedo times the SH
irradiance of the vertex normal, DECA's 9 bands x RGB) and pyrender only rasterises the coloured
mesh, unlit. Two views are supported, both orthographic as DECA's camera is:

    view = crop_view(cam, 224)                                 # DECA's square crop
    view = frame_view(cam, crop_to_frame, 512, (1280, 720))    # the same camera, in a source frame
    with HeadRenderer(model.faces) as renderer:
        rgb, mask = renderer.render(vertices, albedo, light, view)
    pixels = view.project(landmarks)                           # where points land in that image

Light convention: `light` is 9 x 3 (or 27 values, band-major) in DECA's band order
(1, x, y, z, xy, xz, yz, x^2 - y^2, 3z^2 - 1) and normalisation, evaluated on normals in the crop
camera's frame: x right, y down, z away from the viewer (the model's (x, -y, -z)).

EGL: PYOPENGL_PLATFORM is set to "egl" when unset, before pyrender loads, so rendering needs no
display (Mesa's software rasteriser serves when there is no GPU).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from types import TracebackType

import numpy as np

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
import pyrender  # noqa: E402 - must follow the platform choice above

from .view import (AMBIENT_LIGHT, DEPTH_RANGE, N_SH_BANDS, View, crop_view, frame_view,  # noqa: E402,F401 - re-exported
                   sh_shading, shade, vertex_normals)


@dataclass(frozen=True)
class Rendering:
    rgb: np.ndarray  # H x W x 3 uint8, premultiplied by mask: black off the head, blended at its edges
    mask: np.ndarray  # H x W float32 coverage in [0, 1] (antialiased edges)


class _ViewCamera(pyrender.camera.Camera):
    """A pyrender camera whose projection is a View's affine map (the camera pose stays identity)."""

    def __init__(self) -> None:
        super().__init__(znear=0.05, zfar=100.0)
        self.matrix = np.eye(4)

    def get_projection_matrix(self, width: int | None = None, height: int | None = None) -> np.ndarray:
        return self.matrix


class _SharedContext:
    """The process's one offscreen GL context, shared by every HeadRenderer, resized as needed.

    One context, not one per renderer or size: making one costs about half a second, and pyrender's
    EGL backend terminates the display shared by all contexts when any one is deleted, which breaks
    the others. It is deleted when the last renderer using it closes.
    """

    renderer: pyrender.OffscreenRenderer | None = None
    users = 0

    @classmethod
    def acquire(cls) -> None:
        cls.users += 1

    @classmethod
    def sized(cls, width: int, height: int) -> pyrender.OffscreenRenderer:
        if cls.renderer is None:
            cls.renderer = pyrender.OffscreenRenderer(width, height)
        elif (cls.renderer.viewport_width, cls.renderer.viewport_height) != (width, height):
            cls.renderer.viewport_width, cls.renderer.viewport_height = width, height
        return cls.renderer

    @classmethod
    def release(cls) -> None:
        cls.users -= 1
        if cls.users == 0 and cls.renderer is not None:
            cls.renderer.delete()
            cls.renderer = None


class HeadRenderer:
    """Renders one mesh topology (faces fixed) at any size.

    Make one and reuse it for every frame; close it (or use it as a context manager) when done.
    """

    def __init__(self, faces: np.ndarray) -> None:
        self.faces = np.ascontiguousarray(faces, dtype=np.uint32)
        self._open = True
        _SharedContext.acquire()
        self._camera = _ViewCamera()
        self._scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.0, 0.0, 0.0])
        self._scene.add(self._camera, pose=np.eye(4))
        self._material = pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0])

    def render(self, vertices: np.ndarray, albedo: np.ndarray, light: np.ndarray, view: View) -> Rendering:
        """Render posed vertices (V x 3, model space) with albedo (V x 3) and SH light into view."""
        vertices = np.asarray(vertices, dtype=np.float64)
        colours = shade(vertices, self.faces, np.asarray(albedo, dtype=np.float64), light)
        return self.render_colours(vertices, colours, view)

    def render_colours(self, vertices: np.ndarray, colours: np.ndarray, view: View) -> Rendering:
        """Render with given per-vertex colours (V x 3 in [0, 1]) and no shading at all."""
        rgba = np.concatenate([colours, np.ones((len(colours), 1))], 1).astype(np.float32)
        primitive = pyrender.Primitive(positions=np.asarray(vertices, dtype=np.float32), indices=self.faces,
                                       color_0=rgba, material=self._material, mode=pyrender.GLTF.TRIANGLES)
        self._camera.matrix = _projection(view)
        node = self._scene.add(pyrender.Mesh([primitive]))
        try:
            if not self._open:
                raise RuntimeError("this HeadRenderer is closed")
            colour, _ = _SharedContext.sized(view.width, view.height).render(
                self._scene, flags=pyrender.RenderFlags.FLAT | pyrender.RenderFlags.RGBA)
        finally:
            self._scene.remove_node(node)
        return Rendering(rgb=np.ascontiguousarray(colour[..., :3]), mask=colour[..., 3].astype(np.float32) / 255)

    def close(self) -> None:
        if self._open:
            self._open = False
            _SharedContext.release()

    def __enter__(self) -> HeadRenderer:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, tb: TracebackType | None) -> None:
        self.close()


def _projection(view: View) -> np.ndarray:
    """The 4 x 4 OpenGL projection putting model (x, y) where view.project does, z into depth."""
    (a, b), (c, d) = view.linear
    ox, oy = view.offset
    w, h = view.width, view.height
    # Pixels to normalised device coordinates: x' = 2 px / w - 1, y' = 1 - 2 py / h (OpenGL's y is up).
    # Larger model z is nearer the viewer, and OpenGL keeps the smaller depth.
    return np.array([
        [2 * a / w, 2 * b / w, 0.0, 2 * ox / w - 1],
        [-2 * c / h, -2 * d / h, 0.0, 1 - 2 * oy / h],
        [0.0, 0.0, -1 / DEPTH_RANGE, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ])
