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


def _embedding_file(path, **arrays):
    import numpy as np

    good = {"point_ids": np.arange(468, dtype=np.int32), "face_index": np.zeros(468, np.int32),
            "barycentric": np.tile([0.2, 0.3, 0.5], (468, 1))}
    np.savez_compressed(path, **{**good, **arrays})
    return path


@pytest.mark.parametrize("arrays, words", [
    ({"point_ids": np.array(["a"] * 468)}, "point_ids holds <U1 values, expected whole numbers"),
    ({"point_ids": np.full(468, np.nan)}, "point_ids holds float64 values, expected whole numbers"),
    ({"barycentric": np.tile([0.2j, 0.3, 0.5], (468, 1))}, "barycentric holds complex128 values"),
    ({"barycentric": np.tile([-0.5, 0.5, 1.0], (468, 1))}, "inside its triangle"),
    ({"point_ids": np.arange(1), "face_index": np.zeros(1, np.int32), "barycentric": np.array([[1.0, 0, 0]])},
     "1 points, expected at least 30"),
    ({"barycentric": np.zeros((468, 2))}, "expected 3 per face"),
    ({"face_index": np.zeros(468, bool)}, "face_index holds bool values"),
    ({"figures": np.zeros(20 * 2 ** 20, np.uint8)}, "unpacks to over 16 MB"),  # a zip bomb: tiny compressed
])
def test_an_embedding_file_is_checked_like_data(tmp_path, arrays, words):
    from vtfset.heads import load_standin
    from vtfset.packs.embedding import EmbeddingError, read_embedding

    path = _embedding_file(tmp_path / "e.npz", **arrays)
    with pytest.raises(EmbeddingError, match=re.escape(words)) as refused:
        read_embedding(path, load_standin().head.faces)
    assert str(refused.value).startswith(str(path)) and "\n" not in str(refused.value)


def test_an_embedding_that_is_no_npz_is_one_line(tmp_path):
    import numpy as np

    from vtfset.heads import load_standin
    from vtfset.packs.embedding import EmbeddingError, read_embedding

    faces = load_standin().head.faces
    np.save(tmp_path / "plain.npy", np.zeros(3))
    (tmp_path / "empty.npz").write_bytes(b"")
    (tmp_path / "forged.npz").write_bytes(b"PK\x03\x04" + b"\xff" * 64)
    for name in ("plain.npy", "empty.npz", "forged.npz"):
        with pytest.raises(EmbeddingError, match="not an npz embedding file"):
            read_embedding(tmp_path / name, faces)
