"""The fit: per-frame head motion fitted to Face Mesh's dense landmarks (the fit stage; docs/fit.md).

    head = pack_head(load_pack("standin"))        # the pack's head, with its Face Mesh embedding
    outcome = fit_clip(head, head.landmarks_mesh, raw, points, measured, crop224_from_crop, FitConfig())
    outcome.coefficients, outcome.residual_px, outcome.figures

The embedding itself is measured by `derive_embedding` (`vtfset models embed-mesh`).
"""

from __future__ import annotations

import dataclasses

from vtfset.heads.model import HeadModel

from .config import FitConfig
from .embedding import EmbeddingError, derive_embedding, read_embedding, write_embedding

MESH_EMBEDDING = "mesh_embedding"  # the model pack's role of the embedding file
LANDMARKS = "landmarks"  # the role of DECA's landmark_embedding.npy (68 iBUG points on FLAME)

__all__ = ["LANDMARKS", "MESH_EMBEDDING", "EmbeddingError", "FitConfig", "derive_embedding", "fit_clip", "pack_head",
           "read_embedding", "write_embedding"]


def fit_clip(*args, **kwargs):
    """vtfset.fit.solve.fit_clip, imported on first use: torch takes a second to load, and every
    process that only plans a run (status, the CLI's --help) would pay it."""
    from .solve import fit_clip as solve

    return solve(*args, **kwargs)


def pack_head(pack) -> HeadModel:
    """The pack's head model (the stand-in asset, or FLAME's pickle with DECA's 68-point landmark
    file when the pack has one), with the pack's Face Mesh embedding as its `landmarks_mesh`.

    A head without five points of its own (FLAME without DECA's landmark file) takes them from the
    Face Mesh embedding, so QA's landmark figures are measured with any pack that has either."""
    from vtfset.heads import load_flame, load_standin
    from vtfset.heads.layout import MESH_FIVE_POINT_GROUPS

    if pack.kind == "standin":
        head = load_standin(pack.path("head")).head
    else:
        head = load_flame(pack.path("head"), pack.path(LANDMARKS) if LANDMARKS in pack.files else None)
    if MESH_EMBEDDING in pack.files:
        mesh = read_embedding(pack.path(MESH_EMBEDDING), head.faces)
        five = head.landmarks5 if head.landmarks5 is not None else mesh.grouped_by_id(MESH_FIVE_POINT_GROUPS)
        head = dataclasses.replace(head, landmarks_mesh=mesh, landmarks5=five)
    return head
