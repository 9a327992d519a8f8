"""The two rendered panels of a QA frame: the fitted head over the crop, and its detail render.

Overlay: the head model posed by the frame's coefficients, seen through DECA's camera carried from
the 224 crop into the 512 crop, shaded with the frame's SH light and the clip's albedo, then
alpha-blended over the crop (the renderer's coverage mask times `overlay_alpha`).

Detail: DECA shows its detail as a grey head shaded with the frame's light through normals that
carry the UV displacement. Here the mesh is first subdivided (every triangle split in four,
`detail_subdivisions` times, new vertices at edge midpoints, so the surface itself is unchanged)
until its vertices sample the displacement map about once per texel on the face; each vertex moves
along its normal by the displacement sampled at its UV, and the shading normal is the smooth base
normal plus the change the displacement made to the mesh normals. Wrinkles then show as shading,
with no faceting from the coarse mesh. A head model without a UV map (FLAME as loaded from its
pickle has none) gets the grey render without detail, and the result says so.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.sparse

from vtfset.heads import HeadModel
from vtfset.heads.layout import JAW_ROTATION
from vtfset.heads.render import HeadRenderer, View, sh_shading
from vtfset.heads.standin_detail import DetailDecoder, sample_uv_map

# Model axes (x left of the subject, y up, z out of the face) to the crop camera's (x right, y down,
# z away from the viewer), where the SH light is defined (vtfset.heads.render's convention).
MODEL_TO_CAMERA = np.array([1.0, -1.0, -1.0])
# Albedo of a head model that brings none (FLAME's pickle has no texture space): a neutral skin tone.
PLAIN_ALBEDO = np.array([0.75, 0.6, 0.52])


@dataclass(frozen=True, eq=False)
class RenderModel:
    """What the renders need from a model pack: the head, its albedo model, its detail decoder."""

    head: HeadModel
    albedo: Callable[[np.ndarray], np.ndarray] | None  # tex N x 50 -> N x V x 3; None: PLAIN_ALBEDO
    detail_decoder: DetailDecoder | None
    kind: str = "standin"

    @classmethod
    def from_pack(cls, pack, threads: int = 1) -> RenderModel:
        """From a loaded vtfset.packs.ModelPack (standin: its head and albedo; deca: FLAME)."""
        from vtfset.packs import pack_albedo, pack_head

        decoder = DetailDecoder(pack.path("detail_decoder"), threads=threads)
        head = pack_head(pack)  # with its Face Mesh embedding when the pack has one
        return cls(head, pack_albedo(pack), decoder, pack.kind)

    def albedo_of(self, tex: np.ndarray) -> np.ndarray:
        """Per-vertex albedo V x 3 for one frame's tex (50)."""
        if self.albedo is None:
            return np.broadcast_to(PLAIN_ALBEDO, (self.head.n_vertices, 3))
        return self.albedo(np.asarray(tex)[None])[0]


class Normals:
    """Area-weighted vertex normals of one topology (as vtfset.heads.render.vertex_normals), with
    the face-to-vertex sums as one sparse product: ten times faster on the subdivided mesh."""

    def __init__(self, faces: np.ndarray, n_vertices: int) -> None:
        self.faces = np.asarray(faces, dtype=np.int64)
        rows = self.faces.T.ravel()
        cols = np.tile(np.arange(len(self.faces)), 3)
        self.incidence = scipy.sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vertices, len(self.faces)))

    def __call__(self, vertices: np.ndarray) -> np.ndarray:
        corners = vertices[self.faces]
        face_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        normals = np.asarray(self.incidence @ face_normals)
        return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-20)


@dataclass(frozen=True, eq=False)
class Subdivision:
    """Midpoint subdivision of a mesh: new vertices = matrix @ old vertices, with their faces and UVs."""

    matrix: scipy.sparse.csr_matrix  # V' x V
    faces: np.ndarray  # F' x 3
    uv: np.ndarray | None  # V' x 2, one texture coordinate per vertex

    @classmethod
    def of(cls, head: HeadModel, levels: int) -> Subdivision:
        n = head.n_vertices
        matrix = scipy.sparse.identity(n, format="csr")
        faces = np.asarray(head.faces, dtype=np.int64)
        uv = corner_uv = None
        if head.uv is not None:
            # Per vertex, the UV of its first corner: at a seam any side serves (the displacement is
            # zero off the face, where the seams run). Midpoint UVs come from each face's own UV
            # corners, so a seam edge does not average coordinates across the seam.
            uv = np.zeros((n, 2))
            uv[faces[::-1].ravel()] = head.uv.coords[head.uv.faces[::-1].ravel()]
            corner_uv = np.asarray(head.uv.coords, dtype=np.float64)[np.asarray(head.uv.faces, dtype=np.int64)]
        for _ in range(levels):
            faces, matrix, corner_uv, uv = _split(faces, matrix, uv, corner_uv)
        return cls(matrix.tocsr(), faces, uv)

    def apply(self, vertices: np.ndarray) -> np.ndarray:
        return np.asarray(self.matrix @ vertices)


def _split(faces: np.ndarray, matrix, uv, corner_uv):
    """One level: each triangle (a, b, c) into four through the midpoints of its edges."""
    n = matrix.shape[0]
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(edges, axis=1)
    unique, inverse = np.unique(key, axis=0, return_inverse=True)
    inverse = inverse.reshape(3, len(faces)).T  # F x 3: midpoint of edge (0-1), (1-2), (2-0)
    mid = n + inverse
    a, b, c = faces.T
    ab, bc, ca = mid.T
    new_faces = np.concatenate([np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1),
                                np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1)])
    rows = np.repeat(np.arange(len(unique)), 2)
    halves = scipy.sparse.csr_matrix((np.full(2 * len(unique), 0.5), (rows, unique.ravel())), shape=(len(unique), n))
    new_matrix = scipy.sparse.vstack([matrix, halves @ matrix]).tocsr()
    new_uv = new_corner_uv = None
    if uv is not None:
        midpoints = (corner_uv + corner_uv[:, [1, 2, 0]]) / 2  # F x 3 x 2, per face edge
        mid_uv = np.zeros((len(unique), 2))
        mid_uv[inverse[::-1].ravel()] = midpoints[::-1].reshape(-1, 2)
        new_uv = np.concatenate([uv, mid_uv])
        ua, ub, uc = corner_uv[:, 0], corner_uv[:, 1], corner_uv[:, 2]
        mab, mbc, mca = midpoints[:, 0], midpoints[:, 1], midpoints[:, 2]
        new_corner_uv = np.concatenate([np.stack([ua, mab, mca], 1), np.stack([mab, ub, mbc], 1),
                                        np.stack([mca, mbc, uc], 1), np.stack([mab, mbc, mca], 1)])
    return new_faces, new_matrix, new_corner_uv, new_uv


class PanelRenderer:
    """Renders the overlay and detail panels of frames of one head model; reuse it for a clip."""

    def __init__(self, model: RenderModel, subdivisions: int) -> None:
        self.model, self.subdivisions = model, subdivisions
        self.subdivision = Subdivision.of(model.head, subdivisions)
        self._coarse = HeadRenderer(model.head.faces)
        self._fine = HeadRenderer(self.subdivision.faces)
        self._coarse_normals = Normals(model.head.faces, model.head.n_vertices)
        self._fine_normals = Normals(self.subdivision.faces, self.subdivision.matrix.shape[0])

    def close(self) -> None:
        self._coarse.close()
        self._fine.close()

    def __enter__(self) -> PanelRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def posed(self, coefficients: dict[str, np.ndarray], t: int) -> np.ndarray:
        head = self.model.head
        return head.vertices(coefficients["shape"][t:t + 1], coefficients["exp"][t:t + 1],
                             coefficients["pose"][t:t + 1])[0]

    def overlay(self, crop: np.ndarray, vertices: np.ndarray, tex: np.ndarray, light: np.ndarray,
                view: View, alpha: float) -> np.ndarray:
        """The crop (H x W x 3 uint8) with the shaded head blended over it."""
        rendering = self._coarse.render(vertices, self.model.albedo_of(tex), light, view)
        return blend(crop, rendering.rgb, rendering.mask, alpha)

    def displacement(self, coefficients: dict[str, np.ndarray], t: int) -> np.ndarray | None:
        """The frame's UV displacement map (H x W, metres along the normal), or None without a decoder."""
        if self.model.detail_decoder is None:
            return None
        pose = coefficients["pose"][t:t + 1]
        return self.model.detail_decoder.decode(pose[:, JAW_ROTATION], coefficients["exp"][t:t + 1],
                                                coefficients["detail"][t:t + 1])[0, 0]

    def detail(self, vertices: np.ndarray, displacement: np.ndarray | None, light: np.ndarray, view: View,
               grey: float, gain: float) -> np.ndarray:
        """The grey detail render on black (H x W x 3 uint8)."""
        fine = self.subdivision.apply(vertices)
        base_normals = self._fine_normals(fine)
        # The base normal is the coarse mesh's smooth vertex normal carried to the new vertices, so
        # the flat pieces of a subdivided coarse triangle still shade smoothly.
        smooth = self.subdivision.apply(self._coarse_normals(vertices))
        smooth /= np.maximum(np.linalg.norm(smooth, axis=1, keepdims=True), 1e-20)
        normals = smooth
        if displacement is not None and self.subdivision.uv is not None:
            offsets = sample_uv_map(displacement[None, None], self.subdivision.uv)[0] * gain
            displaced = fine + smooth * offsets[:, None]
            normals = smooth + (self._fine_normals(displaced) - base_normals)
            normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-20)
            fine = displaced
        colours = np.clip(grey * sh_shading(normals * MODEL_TO_CAMERA, light), 0.0, 1.0)
        return self._fine.render_colours(fine, colours, view).rgb


def blend(under: np.ndarray, over: np.ndarray, mask: np.ndarray, alpha: float) -> np.ndarray:
    """Alpha-blend a render over an image: under * (1 - alpha * mask) + alpha * over.

    The renderer's rgb is premultiplied by its coverage mask (black off the head, blended at the
    antialiased edges), so the render's own colour enters scaled by alpha only.
    """
    a = (alpha * mask)[..., None]
    out = under.astype(np.float32) * (1 - a) + alpha * over.astype(np.float32)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)
