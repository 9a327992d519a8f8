"""The stand-in head: a procedural head in FLAME's parameter layout, made entirely by this code.

vtfset cannot ship FLAME, so the bundled model pack carries this head instead. It is generated
from a seed: a shell on a latitude-longitude grid shaped into a skull with brows, eye sockets,
cheekbones, a nose, lips with a mouth opening and a chin; two eyeballs; a dark mouth cavity seen
through the open lips. The jaw is skinned to FLAME's jaw joint, so pose[3:6] opens it.

    standin = load_standin()                 # the shipped asset, vtfset/assets/standin_head_v2.npz
    standin.head                             # a HeadModel (shape 100, exp 50, pose 6)
    standin.albedo.colours(tex)              # per-vertex RGB albedo, N x V x 3, from tex N x 50

It says nothing about real faces (docs/models.md). Regenerating from the seed gives the shipped
arrays bit for bit (the generator is vtfset/heads/standin_build.py): `python -m
vtfset.heads.make_assets` rewrites the assets, and the tests compare. This module only loads them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from vtfset.heads.layout import IBUG68_FIVE_POINT_GROUPS
from vtfset.heads.model import HeadModel, LandmarkEmbedding, UVMap

ASSET_DIR = Path(__file__).resolve().parent.parent / "assets"
STANDIN_ASSET = ASSET_DIR / "standin_head_v2.npz"
STANDIN_NAME = "standin_head_v2"
# Head v3: ICT-FaceKit's human head in FLAME's layout (vtfset/heads/ict_build.py, `vtfset models
# build-head`), shipped with its MIT notice (ICT-FaceKit-LICENSE.txt); no pack uses it yet (issue 41).
STANDIN_V3_ASSET = ASSET_DIR / "standin_head_v3.npz"
N_ALBEDO = 50


class Part:
    """Which piece of the head a vertex belongs to (the asset's `vertex_part`)."""

    SKIN = 0
    LEFT_EYE = 1  # the eye on the image's left, the subject's right (-x)
    RIGHT_EYE = 2
    MOUTH = 3  # the cavity behind the lips


# The stand-in's first expression components are named movements (the rest are small random ones).
EXPRESSION_NAMES = (
    "lips_part", "smile", "pucker", "lip_stretch", "upper_lip_raise", "lower_lip_depress", "lips_press",
    "mouth_sideways", "corners_down", "cheeks_puff", "cheeks_raise", "brows_raise", "brows_lower",
    "inner_brows_raise", "eyes_close", "squint", "blink_image_left", "blink_image_right", "nose_wrinkle",
    "chin_raise",
)


@dataclass(frozen=True, eq=False)
class AlbedoModel:
    """Linear per-vertex albedo: colours = mean + basis @ tex, clipped to [0, 1] (linear RGB)."""

    mean: np.ndarray  # V x 3
    basis: np.ndarray  # V x 3 x N_ALBEDO

    def colours(self, tex: np.ndarray) -> np.ndarray:
        """Albedo N x V x 3 (float32) for tex N x 50."""
        tex = np.asarray(tex, dtype=np.float32)
        if tex.ndim != 2 or tex.shape[1] != self.basis.shape[2]:
            raise ValueError(f"tex must be N x {self.basis.shape[2]}, got {tex.shape}")
        return np.clip(self.mean + np.einsum("vck,nk->nvc", self.basis, tex), 0.0, 1.0)


@dataclass(frozen=True, eq=False)
class Standin:
    """The stand-in head, its albedo model and which part each vertex belongs to."""

    head: HeadModel
    albedo: AlbedoModel
    vertex_part: np.ndarray  # V, values of Part


@cache
def load_standin(path: str | os.PathLike[str] = STANDIN_ASSET) -> Standin:
    """Read a stand-in asset (by default the shipped one); cached, as every stage shares it."""
    with np.load(path) as data:
        arrays = {key: data[key] for key in data.files}
    return standin_from_arrays(arrays, name=Path(path).stem)


def standin_from_arrays(arrays: dict[str, np.ndarray], name: str = STANDIN_NAME) -> Standin:
    """A stand-in from an asset's arrays: v2's (procedural, with UVs, no pose correctives) or v3's
    (ICT-FaceKit's head, vtfset/heads/ict_build.py: bases stored as float16, the jaw's pose
    correctives, no UVs yet)."""
    def f32(key: str) -> np.ndarray:
        return arrays[key].astype(np.float32)

    faces = arrays["faces"].astype(np.int64)
    landmarks68 = LandmarkEmbedding(
        vertex_index=arrays["landmarks68_vertex_index"].astype(np.int64),
        weights=arrays["landmarks68_weights"].astype(np.float64),
    )
    uv = UVMap(coords=arrays["uv_coords"], faces=arrays["uv_faces"].astype(np.int64)) if "uv_coords" in arrays else None
    head = HeadModel(
        name=name,
        template=f32("template"),
        shape_basis=f32("shape_basis"),
        expression_basis=f32("expression_basis"),
        # v2 has none (its jaw is a plain hinge); v3's make its jaw rotation reproduce ICT-FaceKit's jawOpen
        pose_correctives=f32("pose_correctives") if "pose_correctives" in arrays else None,
        joint_regressor=arrays["joint_regressor"],
        skinning_weights=arrays["skinning_weights"],
        parents=tuple(int(p) for p in arrays["parents"]),
        faces=faces,
        uv=uv,
        landmarks5=landmarks68.averaged(IBUG68_FIVE_POINT_GROUPS),
        landmarks68=landmarks68,
    )
    return Standin(head=head, albedo=AlbedoModel(f32("albedo_mean"), f32("albedo_basis")),
                   vertex_part=arrays["vertex_part"])
