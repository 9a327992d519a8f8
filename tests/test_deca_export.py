"""`vtfset models export-deca` on checkpoints with DECA's layout made here (random weights).

One test module fixture runs the whole export (ResNet-50 x 2, some seconds); the refusals use
checkpoints with torch's default init and fail before any ONNX is written.
"""

from __future__ import annotations

import contextlib
import io
import os
import pickle
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from test_flame_loader import flame_arrays, write_flame, write_landmark_embedding
from vtfset.cli import EXIT_BAD_INPUT, main
from vtfset.encoder import deca_export
from vtfset.encoder.contract import OUTPUTS, PACKED_ORDER, Encoder, check_model
from vtfset.encoder.deca_arch import CHECKPOINT_KEYS, build_deca
from vtfset.encoder.deca_export import DecaExportError, export_deca, random_deca_checkpoint
from vtfset.packs import load_pack

pytestmark = pytest.mark.slow

StateDicts = dict[str, dict[str, torch.Tensor]]


@pytest.fixture(scope="module")
def flame_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("flame") / "generic_model.pkl"
    write_flame(path, flame_arrays(np.random.default_rng(0)))
    return path


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory, flame_file: Path) -> tuple[Path, str]:
    """A random DECA-layout checkpoint exported through the CLI, with a DECA-layout landmark file:
    the pack folder and what it printed."""
    folder = tmp_path_factory.mktemp("deca")
    checkpoint = random_deca_checkpoint(folder / "deca_model.tar", seed=0)
    write_landmark_embedding(folder / "my_landmarks.npy", np.random.default_rng(2))
    out = folder / "packs" / "deca"
    printed = io.StringIO()  # capsys is function-scoped, this fixture is not
    with contextlib.redirect_stdout(printed):
        code = main(["models", "export-deca", "--checkpoint", str(checkpoint), "--flame", str(flame_file),
                     "--out", str(out), "--landmarks", str(folder / "my_landmarks.npy")])
    assert code == 0, printed.getvalue()
    return out, printed.getvalue()


@pytest.fixture(scope="module")
def default_state_dicts() -> StateDicts:
    return {key: module.state_dict() for key, module in build_deca().items()}


@pytest.fixture
def write_checkpoint(tmp_path: Path, default_state_dicts: StateDicts) -> Callable[..., Path]:
    """Save DECA's three state_dicts after `change` has edited (a copy of) them."""

    def write(change: Callable[[StateDicts], None]) -> Path:
        state_dicts = {key: dict(value) for key, value in default_state_dicts.items()}
        change(state_dicts)
        path = tmp_path / "deca_model.tar"
        torch.save(state_dicts, path)
        return path

    return write


def test_export_round_trips_within_tolerance(exported: tuple[Path, str]) -> None:
    """The exported ONNX against the checkpoint's own networks in torch, checked here (not by
    reading the figure the exporter reports about itself)."""
    out, printed = exported
    checkpoint = torch.load(out.parent.parent / "deca_model.tar", weights_only=True)
    networks = build_deca()
    for key, module in networks.items():
        module.load_state_dict(checkpoint[key])
    image = torch.rand(2, 3, 224, 224, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        packed, detail = networks["E_flame"](image).numpy(), networks["E_detail"](image).numpy()
        code = torch.rand(2, 181, generator=torch.Generator().manual_seed(6))
        displacement = networks["D_detail"](code).numpy()
    pack = load_pack(out)
    got = Encoder.load(pack.path("encoder"), threads=1)(image.numpy())
    widths = np.cumsum([0] + [OUTPUTS[name] for name in PACKED_ORDER])
    for name, a, b in zip(PACKED_ORDER, widths[:-1], widths[1:]):
        assert np.abs(got[name] - packed[:, a:b]).max() < 1e-4, name
    assert np.abs(got["detail"] - detail).max() < 1e-4
    session = ort.InferenceSession(str(pack.path("detail_decoder")), providers=["CPUExecutionProvider"])
    decoded = session.run(None, {session.get_inputs()[0].name: code.numpy()})[0]
    assert np.abs(decoded - displacement).max() < 1e-4
    assert "max abs difference" in printed and str(out) in printed


def test_exported_encoder_meets_the_contract(exported: tuple[Path, str]) -> None:
    out, _ = exported
    report = check_model(out / deca_export.ENCODER_FILE, batch=1)
    assert report.ok and report.layout == "named" and report.dynamic_batch, report.text()


def test_pack_loads_with_checksums_and_holds_the_flame_file(exported: tuple[Path, str], flame_file: Path) -> None:
    out, _ = exported
    pack = load_pack(out)
    assert pack.kind == "deca" and set(pack.files) == {"encoder", "detail_decoder", "head", "landmarks"}
    assert pack.path("head").read_bytes() == flame_file.read_bytes()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no staging folder left


def test_qa_measures_landmark_figures_with_the_exported_pack(exported: tuple[Path, str], tmp_path: Path) -> None:
    """QA with a deca pack: the landmark file gives FLAME its five points, so the landmark error is
    measured and the WORST frames are chosen by it (a random head is far off: the error is large)."""
    from vtfset.bench.clip import KnownClip, write_known_clip
    from vtfset.qa.panels import RenderModel
    from vtfset.qa.render import render_clip
    from vtfset.qa.config import RenderConfig

    out, _ = exported
    model = RenderModel.from_pack(load_pack(out))
    assert model.head.landmarks68 is not None and model.head.landmarks5 is not None
    clip = write_known_clip(tmp_path / "clip", KnownClip(frames=8, size=96))
    record = render_clip(clip, model, RenderConfig(sample_frames=2, worst_frames=1, worst_min_gap_s=0.05,
                                                   detail_subdivisions=0, sheet_panel_px=64), tmp_path / "qa")
    assert record["metrics"]["landmark_error"] is not None and record["worst_by"] == "landmarks"
    assert not {"landmark_error", "jitter"} & set(record["unmeasured"]) and len(record["worst_frames"]) == 1


def test_a_flame_pack_without_a_landmark_file_takes_five_points_from_its_face_mesh_embedding(
        exported: tuple[Path, str], tmp_path: Path) -> None:
    from vtfset.packs import write_pack
    from vtfset.packs import pack_head, write_embedding
    from vtfset.heads.layout import MESH_FIVE_POINT_GROUPS

    out, _ = exported
    pack = load_pack(out)
    folder = tmp_path / "pack"
    folder.mkdir()
    shutil.copyfile(pack.path("head"), folder / "generic_model.pkl")  # the head is all pack_head reads
    ids = np.array(sorted({p for group in MESH_FIVE_POINT_GROUPS for p in group} | {10, 152}))
    rng = np.random.default_rng(4)
    n_faces = len(pack_head(pack).faces)
    write_embedding(folder / "mesh.npz", rng.integers(0, n_faces, len(ids)), rng.dirichlet(np.ones(3), len(ids)),
                    ids, {})
    files = {"head": "generic_model.pkl", "mesh_embedding": "mesh.npz"}
    write_pack(folder, "deca", "deca-mesh", "1", files)
    head = pack_head(load_pack(folder, need=("head",)))
    assert head.landmarks68 is None and head.landmarks5 is not None
    vertices = head.template[None]
    mesh = head.landmarks_mesh.locate(vertices)[0]
    row = {int(p): i for i, p in enumerate(ids)}
    expected = [mesh[[row[p] for p in group]].mean(0) for group in MESH_FIVE_POINT_GROUPS]
    np.testing.assert_allclose(head.landmarks5.locate(vertices)[0], expected)
    # Without the points a group needs, the head has no five points (and QA says so) rather than wrong ones.
    lacking = np.array([p for p in range(468) if p not in set(MESH_FIVE_POINT_GROUPS[0])][:40])  # no eye-0 point
    write_embedding(folder / "mesh.npz", rng.integers(0, n_faces, len(lacking)), rng.dirichlet(np.ones(3), len(lacking)),
                    lacking, {})
    write_pack(folder, "deca", "deca-mesh", "2", files)
    assert pack_head(load_pack(folder, need=("head",))).landmarks5 is None


def test_missing_key_is_refused_naming_it(write_checkpoint: Callable[..., Path], flame_file: Path,
                                          tmp_path: Path) -> None:
    checkpoint = write_checkpoint(lambda s: s["E_detail"].pop("encoder.layer3.2.bn2.running_var"))
    with pytest.raises(DecaExportError, match=r"E_detail: missing key 'encoder\.layer3\.2\.bn2\.running_var'"):
        export_deca(checkpoint, flame_file, tmp_path / "pack")
    assert not (tmp_path / "pack").exists()


def test_unexpected_key_is_refused_by_the_cli_naming_it(write_checkpoint: Callable[..., Path], flame_file: Path,
                                                        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    checkpoint = write_checkpoint(lambda s: s["D_detail"].update({"conv_blocks.22.weight": torch.zeros(1)}))
    code = main(["models", "export-deca", "--checkpoint", str(checkpoint), "--flame", str(flame_file),
                 "--out", str(tmp_path / "pack")])
    assert code == EXIT_BAD_INPUT
    error = capsys.readouterr().err
    assert str(checkpoint) in error and "D_detail: unexpected key 'conv_blocks.22.weight'" in error


def test_wrong_shape_is_refused_naming_key_and_shapes(write_checkpoint: Callable[..., Path],
                                                      flame_file: Path, tmp_path: Path) -> None:
    # A checkpoint whose E_flame regresses another parameter count (not DECA's 236).
    checkpoint = write_checkpoint(lambda s: s["E_flame"].update({"layers.2.bias": torch.zeros(239)}))
    with pytest.raises(DecaExportError, match=r"E_flame: key 'layers\.2\.bias' has shape \(239,\), expected \(236,\)"):
        export_deca(checkpoint, flame_file, tmp_path / "pack")


def test_missing_entry_is_refused(write_checkpoint: Callable[..., Path], flame_file: Path, tmp_path: Path) -> None:
    checkpoint = write_checkpoint(lambda s: s.pop("D_detail"))
    with pytest.raises(DecaExportError, match="missing entry 'D_detail'"):
        export_deca(checkpoint, flame_file, tmp_path / "pack")


class _RunsShell:
    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self) -> tuple[object, ...]:
        return (os.system, (self.command,))


def test_checkpoint_that_would_run_code_is_refused_unrun(tmp_path: Path, flame_file: Path) -> None:
    marker = tmp_path / "ran"
    checkpoint = tmp_path / "deca_model.tar"
    torch.save({key: {"evil": _RunsShell(f"touch {marker}")} for key in CHECKPOINT_KEYS}, checkpoint)
    with pytest.raises(DecaExportError, match=r"refused: loading it would run arbitrary pickle code.*system"):
        export_deca(checkpoint, flame_file, tmp_path / "pack")
    assert not marker.exists()


def test_missing_files_and_a_used_folder_are_refused_by_name(tmp_path: Path, flame_file: Path) -> None:
    with pytest.raises(DecaExportError, match=r"nowhere\.tar: no such file \(the DECA checkpoint\)"):
        export_deca(tmp_path / "nowhere.tar", flame_file, tmp_path / "pack")
    checkpoint = tmp_path / "deca_model.tar"
    checkpoint.write_bytes(b"")
    with pytest.raises(DecaExportError, match=r"nowhere\.pkl: no such file \(the FLAME model\)"):
        export_deca(checkpoint, tmp_path / "nowhere.pkl", tmp_path / "pack")
    used = tmp_path / "used"
    used.mkdir()
    (used / "something").write_text("keep me")
    with pytest.raises(DecaExportError, match="already exists and is not an empty folder"):
        export_deca(checkpoint, flame_file, used)


def test_bad_flame_file_is_refused_naming_it(write_checkpoint: Callable[..., Path], tmp_path: Path) -> None:
    checkpoint = write_checkpoint(lambda s: None)
    flame = tmp_path / "generic_model.pkl"
    flame.write_bytes(pickle.dumps({"v_template": np.zeros((3, 3))}, protocol=2))
    with pytest.raises(DecaExportError, match=str(flame)):
        export_deca(checkpoint, flame, tmp_path / "pack")


def test_a_failure_during_export_leaves_no_half_pack(write_checkpoint: Callable[..., Path], flame_file: Path,
                                                     tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def fail_midway(networks: object, path: Path) -> None:
        path.write_bytes(b"half an onnx file")
        raise RuntimeError("export failed midway")

    monkeypatch.setattr(deca_export, "export_encoder", fail_midway)
    checkpoint = write_checkpoint(lambda s: None)
    out = tmp_path / "packs" / "deca"
    with pytest.raises(RuntimeError, match="midway"):
        export_deca(checkpoint, flame_file, out)
    assert list(out.parent.iterdir()) == []
