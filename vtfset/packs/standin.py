"""The `standin` kind: the pack vtfset ships (vtfset/assets/), its head the stand-in asset with its
own albedo model and its own face regions (docs/models.md)."""

from __future__ import annotations

from pathlib import Path

from .kinds import PackKind


def _head(pack):
    from vtfset.heads import load_standin

    return load_standin(pack.path("head")).head


def _albedo(pack):
    from vtfset.heads import load_standin

    return load_standin(pack.path("head")).albedo.colours


def _regions(pack, regions: Path | None):
    from vtfset.heads import load_standin
    from vtfset.heads.regions import standin_regions

    if regions is not None:
        raise ValueError(f"--regions {regions}: the clips drive the stand-in head, whose regions vtfset "
                         "defines itself; --regions is FLAME's region masks, for a deca pack's clips")
    standin = load_standin(pack.path("head")) if pack is not None else load_standin()
    return standin.head, standin_regions(standin.head, standin.vertex_part), "stand-in head"


KIND = PackKind(name="standin", made_by="bundled with vtfset (encode.pack = \"standin\")",
                bundled=Path(__file__).resolve().parent.parent / "assets",
                head=_head, albedo=_albedo, regions=_regions)
