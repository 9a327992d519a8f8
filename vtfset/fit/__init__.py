"""The fit: per-frame head motion fitted to Face Mesh's dense landmarks (the fit stage; docs/fit.md).

    head = pack_head(load_pack("standin"))        # vtfset.packs: the pack's head, with its Face Mesh embedding
    outcome = fit_clip(head, head.landmarks_mesh, raw, points, measured, crop224_from_crop, FitConfig())
    outcome.coefficients, outcome.residual_px, outcome.figures

The embedding itself is measured by `derive_embedding` (`vtfset models embed-mesh`).
"""

from __future__ import annotations

from .config import FitConfig
from .embedding import derive_embedding

__all__ = ["FitConfig", "derive_embedding", "fit_clip"]


def fit_clip(*args, **kwargs):
    """vtfset.fit.solve.fit_clip, imported on first use: torch takes a second to load, and every
    process that only plans a run (status, the CLI's --help) would pay it."""
    from .solve import fit_clip as solve

    return solve(*args, **kwargs)
