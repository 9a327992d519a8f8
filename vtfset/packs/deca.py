"""The `deca` kind: a pack the user builds from DECA's released checkpoint and FLAME's model, which
their licences forbid us to ship (`vtfset models export-deca`, docs/deca.md). Its head is FLAME, with
DECA's 68-point landmark file when the pack has one; it has no albedo model of ours, and its face
regions come from FLAME's region masks (FLAME_masks.pkl, from the FLAME download)."""

from __future__ import annotations

from pathlib import Path

from .kinds import PackKind, RegionsUnavailable, pack_head

LANDMARKS = "landmarks"  # the role of DECA's landmark_embedding.npy (68 iBUG points on FLAME)


def _head(pack):
    from vtfset.heads import load_flame

    return load_flame(pack.path("head"), pack.path(LANDMARKS) if LANDMARKS in pack.files else None)


def _albedo(pack):
    return None


def _regions(pack, regions: Path | None):
    from vtfset.heads.regions import flame_regions, read_flame_masks

    if regions is not None and pack is None:
        raise ValueError(f"--regions {regions}: needs --pack DIR, the pack whose FLAME head the regions are of")
    if pack is None or regions is None:
        raise RegionsUnavailable("the clips drive the deca pack's head (FLAME); LVE, FDD and MOD need its lip "
                                 "and upper-face regions: pass --pack DIR (the pack the shards were made with) and "
                                 "--regions FLAME_masks.pkl (from the FLAME download)")
    head = pack_head(pack)
    return head, flame_regions(head, read_flame_masks(Path(regions)), regions), \
        f"deca pack's head ({head.name}) with the regions of {regions}"


KIND = PackKind(name="deca", made_by="vtfset models export-deca --checkpoint deca_model.tar --flame "
                                     "generic_model.pkl --out DIR (docs/deca.md)",
                bundled=None, head=_head, albedo=_albedo, regions=_regions, flame_coefficients=True)
