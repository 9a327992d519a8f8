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

__all__ = ["MESH_EMBEDDING", "EmbeddingError", "FitConfig", "derive_embedding", "fit_clip", "pack_head",
           "read_embedding", "write_embedding"]


def fit_clip(*args, **kwargs):
    """vtfset.fit.solve.fit_clip, imported on first use: torch takes a second to load, and every
    process that only plans a run (status, the CLI's --help) would pay it."""
    from .solve import fit_clip as solve

    return solve(*args, **kwargs)


def pack_head(pack) -> HeadModel:
    """The pack's head model (the stand-in asset, or FLAME's pickle), with the pack's Face Mesh
    embedding as its `landmarks_mesh` when the pack has one."""
    from vtfset.heads import load_flame, load_standin

    head = load_standin(pack.path("head")).head if pack.kind == "standin" else load_flame(pack.path("head"))
    if MESH_EMBEDDING in pack.files:
        head = dataclasses.replace(head, landmarks_mesh=read_embedding(pack.path(MESH_EMBEDDING), head.faces))
    return head
