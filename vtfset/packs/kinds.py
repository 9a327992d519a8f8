"""The pack-kind registry: what each kind of model pack provides beyond the files pack.toml names.

A kind is one module (vtfset/packs/standin.py, vtfset/packs/deca.py) that declares a `PackKind`,
plus its entry in vtfset/packs/registry.py. Everything that differs between kinds is here, and nothing else in
vtfset asks which kind a pack is: the fit, QA's renders, `models embed-mesh` and the trainer's
vertex metrics call the kind's functions.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from vtfset.heads.model import HeadModel
    from vtfset.heads.regions import FaceRegions

    from .files import ModelPack

MESH_EMBEDDING = "mesh_embedding"  # the role of the Face Mesh embedding file (vtfset/packs/embedding.py)


class RegionsUnavailable(Exception):
    """The vertex metrics cannot be had for this head with what was given; the message says why and
    what to pass (reported as unavailable, never guessed)."""


@dataclass(frozen=True)
class PackKind:
    name: str
    made_by: str  # how a user gets a pack of this kind, for error messages
    bundled: Path | None  # the folder of the pack shipped in vtfset, if one is
    # The pack's head model from its own files (the Face Mesh embedding is added by pack_head).
    head: Callable[[ModelPack], HeadModel]
    # tex N x 50 -> per-vertex albedo N x V x 3 in [0, 1]; None: the head has no albedo model.
    albedo: Callable[[ModelPack], Callable[[np.ndarray], np.ndarray] | None]
    # The trainer's vertex-metric regions for this kind's head: (head, regions, what the report says
    # of them), from the pack (None: not given) and a regions file (None: not given). Raises
    # RegionsUnavailable, or ValueError naming the option at fault.
    regions: Callable[[ModelPack | None, Path | None], tuple[HeadModel, FaceRegions, str]]
    # Whether its coefficients are FLAME's (a deca pack's), or another head's in FLAME's layout (the
    # stand-in's), which the dataset's card and Table 1 must say.
    flame_coefficients: bool = False


def pack_kind(name: str) -> PackKind:
    from .registry import KINDS

    if name not in KINDS:
        raise ValueError(f"pack kind {name!r}: expected one of {', '.join(KINDS)}")
    return KINDS[name]


def pack_head(pack: ModelPack) -> HeadModel:
    """The pack's head model, with the pack's Face Mesh embedding as its `landmarks_mesh`.

    A head without five points of its own (FLAME without DECA's landmark file) takes them from the
    Face Mesh embedding, so QA's landmark figures are measured with any pack that has either."""
    from vtfset.heads.layout import MESH_FIVE_POINT_GROUPS

    from .embedding import read_embedding

    head = pack_kind(pack.kind).head(pack)
    if MESH_EMBEDDING in pack.files:
        mesh = read_embedding(pack.path(MESH_EMBEDDING), head.faces)
        five = head.landmarks5 if head.landmarks5 is not None else mesh.grouped_by_id(MESH_FIVE_POINT_GROUPS)
        head = dataclasses.replace(head, landmarks_mesh=mesh, landmarks5=five)
    return head


def pack_albedo(pack: ModelPack) -> Callable[[np.ndarray], np.ndarray] | None:
    return pack_kind(pack.kind).albedo(pack)
