"""The pack-kind registry (vtfset/packs/): each kind declared once, with what it provides; a new kind
is one module and one registry entry; nothing outside vtfset/packs/ asks which kind a pack is."""

import dataclasses
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from vtfset.packs import (KINDS, MESH_EMBEDDING, PackError, RegionsUnavailable, load_pack, pack_albedo, pack_head,
                          pack_kind, write_pack)
from vtfset.packs import registry

PACKAGE = Path(__file__).resolve().parent.parent / "vtfset"


def test_each_kind_provides_its_head_albedo_and_regions():
    standin = load_pack("standin")
    head = pack_head(standin)
    assert head.landmarks_mesh is not None and head.landmarks5 is not None  # the pack's embedding added
    colours = pack_albedo(standin)(np.zeros((2, 50)))
    assert colours.shape == (2, head.n_vertices, 3) and 0 <= colours.min() and colours.max() <= 1
    region_head, regions, note = pack_kind("standin").regions(None, None)  # the bundled head when no pack is given
    assert region_head.n_vertices == head.n_vertices and len(regions.lips) and note == "stand-in head"
    with pytest.raises(ValueError, match="whose regions vtfset defines itself"):
        pack_kind("standin").regions(standin, Path("FLAME_masks.pkl"))
    deca = pack_kind("deca")
    assert deca.bundled is None and "export-deca" in deca.made_by
    with pytest.raises(RegionsUnavailable, match="--regions FLAME_masks.pkl"):
        deca.regions(None, None)
    with pytest.raises(ValueError, match="needs --pack DIR"):
        deca.regions(None, Path("FLAME_masks.pkl"))
    with pytest.raises(ValueError, match="pack kind 'emoca': expected one of standin, deca"):
        pack_kind("emoca")


def test_a_new_kind_is_one_module_and_one_registry_entry(monkeypatch, tmp_path):
    """A kind registered as docs/architecture.md says: pack.toml may name it, and QA's render model,
    the fit's head and the trainer's regions come from its functions."""
    from vtfset.qa.panels import RenderModel

    folder = tmp_path / "toy-pack"
    with pytest.raises(PackError, match="kind 'toy': expected one of standin, deca"):
        write_pack(tmp_path, "toy", "toy", "1", {})
    toy = dataclasses.replace(KINDS["standin"], name="toy", made_by="a test", bundled=None)
    monkeypatch.setitem(registry.KINDS, "toy", toy)
    bundled = load_pack("standin")
    folder.mkdir()
    files = {}
    for role in ("encoder", "detail_decoder", "head", MESH_EMBEDDING):
        source = bundled.path(role)
        shutil.copyfile(source, folder / source.name)
        files[role] = source.name
    write_pack(folder, "toy", "toy", "1", files)
    pack = load_pack(folder)
    assert pack.kind == "toy" and pack_head(pack).landmarks_mesh is not None
    model = RenderModel.from_pack(pack)
    assert model.kind == "toy" and model.albedo_of(np.zeros(50)).shape == (model.head.n_vertices, 3)
    assert pack_kind("toy").regions(pack, None)[2] == "stand-in head"


def test_no_module_outside_packs_asks_which_kind_a_pack_is():
    asks = re.compile(r"\.kind\s*[!=]=\s*['\"]|kind\s+in\s+\(['\"](standin|deca)")
    found = [f"{path.relative_to(PACKAGE)}:{n}" for path in sorted(PACKAGE.rglob("*.py"))
             if "packs" not in path.relative_to(PACKAGE).parts
             for n, line in enumerate(path.read_text().splitlines(), 1) if asks.search(line)]
    assert not found, f"branch on the kind's functions (vtfset/packs/kinds.py) instead: {found}"


def test_clips_of_a_head_no_kind_names_get_the_vertex_metrics_reported_unavailable():
    """Samples whose json names no pack kind (the trainer calls their head "unknown") are scored
    without the vertex metrics, and the report says why; it is not an error."""
    from types import SimpleNamespace

    from vtfset.trainer.eval import _vertex_setup

    metrics, why = _vertex_setup([SimpleNamespace(head="unknown")], None, None)
    assert metrics is None and why.startswith("unavailable:") and "unknown head" in why
