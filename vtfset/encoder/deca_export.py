"""Build a `deca` model pack from the user's DECA checkpoint and FLAME model.

    report = export_deca(Path("deca_model.tar"), Path("generic_model.pkl"), Path("packs/deca"))

The checkpoint is read with torch's weights-only loader (a file that needs arbitrary pickle code is
refused), loaded strictly into vtfset's own DECA networks (deca_arch.py), exported to ONNX and
checked with ONNX Runtime against torch on random inputs. The FLAME model is validated by the
restricted FLAME loader and copied into the pack. The pack is built in a hidden folder beside
`out` and renamed into place only when every check has passed, so a failure leaves no half pack.

Pack contents: deca_encoder.onnx (the contract's `image` input and named outputs),
deca_detail_decoder.onnx (`code` N x 181 -> `displacement` N x 1 x 256 x 256), the FLAME pickle
under its own name, export_report.json (sources' sha256, measured differences) and pack.toml.

`random_deca_checkpoint` and `export_random_deca_encoder` make a DECA-layout model with random
weights, for the tests and for the encoder bench (a DECA-sized model without DECA's files).
"""

from __future__ import annotations

import json
import pickle
import shutil
import tempfile
import time
import warnings
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
from torch import nn

from vtfset.encoder.contract import INPUT_NAME, INPUT_SIZE, OUTPUTS, Encoder
from vtfset.encoder.deca_arch import CHECKPOINT_KEYS, N_DETAIL_INPUT, ContractEncoder, build_deca, randomize
from vtfset.packs import sha256_of, write_pack
from vtfset.heads import load_flame
from vtfset.heads.model import HeadModelError
from vtfset.heads.safe_pickle import UnsafePickleError
from vtfset.heads.standin_detail import INPUT_NAME as DETAIL_INPUT_NAME
from vtfset.heads.standin_detail import OUTPUT_NAME as DETAIL_OUTPUT_NAME
from vtfset.atomic import fsync_dir, fsync_tree

EXPORTER_VERSION = "1"
OPSET = 17
TOLERANCE = 1e-4  # max abs difference allowed between ONNX Runtime and torch
CHECK_BATCH = 2  # differs from the export's batch of 1, so the check also proves the batch is dynamic
ENCODER_FILE = "deca_encoder.onnx"
DETAIL_DECODER_FILE = "deca_detail_decoder.onnx"
LANDMARKS_FILE = "landmark_embedding.npy"  # DECA's own name for it, whatever the user's copy is called
REPORT_FILE = "export_report.json"
_TORCH_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C  # the first value of torch's legacy save format
_WEIGHTS_ONLY_REFUSAL = "Weights only load failed"  # how torch.load starts the message


class DecaExportError(ValueError):
    """A checkpoint, FLAME file or output folder that the exporter refuses; the message says why."""


def export_deca(checkpoint: Path, flame: Path, out: Path, landmarks: Path | None = None,
                log: Callable[[str], None] = lambda line: None) -> dict:
    """Export DECA's checkpoint and FLAME's model (and DECA's landmark_embedding.npy, when given)
    into a `deca` pack at out; returns a report. `log` hears each step as it starts."""
    started = time.perf_counter()
    checkpoint, flame, out = Path(checkpoint), Path(flame), Path(out)
    landmarks = None if landmarks is None else Path(landmarks)
    for path, what in ((checkpoint, "DECA checkpoint"), (flame, "FLAME model"), (landmarks, "DECA landmark file")):
        if path is not None and not path.is_file():
            raise DecaExportError(f"{path}: no such file (the {what})")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DecaExportError(f"{out}: already exists and is not an empty folder; choose a new --out or remove it")

    log(f"reading {checkpoint}")
    state_dicts, ignored_entries = load_checkpoint(checkpoint)
    networks = build_deca()
    for key in CHECKPOINT_KEYS:
        load_strictly(networks[key], state_dicts[key], checkpoint, key)
    try:
        load_flame(flame, landmarks)
    except (HeadModelError, UnsafePickleError) as error:
        raise DecaExportError(str(error)) from None

    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.partial-"))
    try:
        log("exporting the encoder (E_flame + E_detail) to ONNX")
        export_encoder(networks, staging / ENCODER_FILE)
        log("exporting the detail decoder (D_detail) to ONNX")
        export_detail_decoder(networks["D_detail"], staging / DETAIL_DECODER_FILE)
        log("checking ONNX Runtime against torch")
        differences = {"encoder": encoder_difference(networks, staging / ENCODER_FILE),
                       "detail_decoder": detail_decoder_difference(networks["D_detail"], staging / DETAIL_DECODER_FILE)}
        for role, difference in differences.items():
            if not difference <= TOLERANCE:  # also catches NaN
                raise DecaExportError(f"{checkpoint}: the exported {role} differs from torch by {difference:.3g} "
                                      f"(allowed {TOLERANCE:g}); no pack was written")
        shutil.copyfile(flame, staging / flame.name)
        files = {"encoder": ENCODER_FILE, "detail_decoder": DETAIL_DECODER_FILE, "head": flame.name}
        if landmarks is not None:
            shutil.copyfile(landmarks, staging / LANDMARKS_FILE)
            files["landmarks"] = LANDMARKS_FILE
        report = {
            "exporter_version": EXPORTER_VERSION,
            "checkpoint": {"path": str(checkpoint.resolve()), "sha256": sha256_of(checkpoint),
                           "ignored_entries": ignored_entries},
            "flame": {"path": str(flame.resolve()), "sha256": sha256_of(flame)},
            "landmarks": None if landmarks is None else {"path": str(landmarks.resolve()),
                                                         "sha256": sha256_of(landmarks)},
            "onnx_opset": OPSET,
            "torch_version": torch.__version__,
            "onnxruntime_version": ort.__version__,
            "max_abs_difference": differences,
            "tolerance": TOLERANCE,
        }
        (staging / REPORT_FILE).write_text(json.dumps(report, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        write_pack(staging, "deca", "deca", EXPORTER_VERSION, files)
        fsync_tree(staging)
        staging.chmod(0o755)  # mkdtemp makes it private; a pack is an ordinary folder
        staging.replace(out)  # onto a missing or empty folder: atomic on POSIX
        fsync_dir(out.parent)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    report["out"] = str(out)
    report["files"] = {role: str(out / name) for role, name in files.items()}
    report["seconds"] = round(time.perf_counter() - started, 1)
    return report


def is_torch_file(path: Path) -> bool:
    """Whether the file is in one of torch.save's formats: a zip archive holding `<name>/data.pkl`,
    or the legacy format, a pickle stream that starts with torch's magic number."""
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as archive:
            return any(name.endswith("/data.pkl") or name == "data.pkl" for name in archive.namelist())
    try:
        with open(path, "rb") as f:
            first = _MagicOnly(f).load()
    except Exception:  # noqa: BLE001 - anything that is not a plain integer first is not torch's
        return False
    return first == _TORCH_LEGACY_MAGIC


class _MagicOnly(pickle.Unpickler):
    """Reads the first pickled value of a file and refuses every global, so nothing is built or run."""

    def find_class(self, module: str, name: str):
        raise pickle.UnpicklingError(f"global {module}.{name}")


def load_checkpoint(path: Path) -> tuple[dict[str, Mapping[str, torch.Tensor]], list[str]]:
    """The three state_dicts of a DECA checkpoint, and the names of the entries not used."""
    if not is_torch_file(path):
        raise DecaExportError(f"{path}: not a torch checkpoint (expected DECA's deca_model.tar, as torch.save "
                              "writes it; this file is another kind: check the --checkpoint path)")
    try:
        content = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        message = str(error)
        if not message.startswith(_WEIGHTS_ONLY_REFUSAL):
            raise DecaExportError(f"{path}: not a readable torch checkpoint ({message})") from None
        # torch's message suggests weights_only=False; the line worth showing names the refused global.
        reason = next((line.strip() for line in message.splitlines() if "GLOBAL" in line), message)
        raise DecaExportError(
            f"{path}: refused: loading it would run arbitrary pickle code, which vtfset never does "
            f"(a genuine deca_model.tar holds only tensors and plain values). {reason}"
        ) from None
    except Exception as error:  # a damaged file can fail in many ways (EOFError, KeyError, RuntimeError ...)
        raise DecaExportError(f"{path}: not a readable torch checkpoint ({type(error).__name__}: {error})") from None
    if not isinstance(content, Mapping):
        raise DecaExportError(f"{path}: expected a dict with entries {', '.join(CHECKPOINT_KEYS)}, "
                              f"found a {type(content).__name__}")
    missing = [key for key in CHECKPOINT_KEYS if key not in content]
    if missing:
        raise DecaExportError(f"{path}: missing entry {', '.join(map(repr, missing))} (a DECA checkpoint has "
                              f"{', '.join(CHECKPOINT_KEYS)}; found {', '.join(map(repr, content)) or 'none'})")
    for key in CHECKPOINT_KEYS:
        if not isinstance(content[key], Mapping):
            raise DecaExportError(f"{path}: entry {key!r} is a {type(content[key]).__name__}, expected a state_dict")
    ignored = sorted(str(key) for key in content if key not in CHECKPOINT_KEYS)
    return {key: content[key] for key in CHECKPOINT_KEYS}, ignored


def load_strictly(module: nn.Module, state_dict: Mapping[str, torch.Tensor], path: Path, entry: str) -> None:
    """load_state_dict(strict=True), with an error naming the first wrong key, entry and file."""
    expected = module.state_dict()
    for key, value in state_dict.items():
        if key not in expected:
            raise DecaExportError(f"{path}: {entry}: unexpected key {key!r} (not a parameter of DECA's {entry})")
        if not isinstance(value, torch.Tensor) or value.shape != expected[key].shape:
            found = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise DecaExportError(f"{path}: {entry}: key {key!r} has shape {found}, "
                                  f"expected {tuple(expected[key].shape)}")
    for key in expected:
        if key not in state_dict:
            raise DecaExportError(f"{path}: {entry}: missing key {key!r}")
    module.load_state_dict(state_dict, strict=True)
    module.eval()


def _onnx_export(module: nn.Module, example: torch.Tensor, path: Path, inputs: list[str], outputs: list[str]) -> None:
    with warnings.catch_warnings():
        # The TorchScript exporter is deprecated in favour of dynamo, which needs onnxscript (not a
        # dependency); it exports these plain convolutional graphs exactly.
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(module, (example,), str(path), input_names=inputs, output_names=outputs,
                          dynamic_axes={name: {0: "N"} for name in inputs + outputs},
                          opset_version=OPSET, dynamo=False)


def export_encoder(networks: dict[str, nn.Module], path: Path) -> None:
    """E_flame and E_detail as one ONNX model meeting the contract with named outputs."""
    encoder = ContractEncoder(networks["E_flame"], networks["E_detail"]).eval()
    _onnx_export(encoder, torch.zeros(1, 3, INPUT_SIZE, INPUT_SIZE), path, [INPUT_NAME], list(OUTPUTS))


def export_detail_decoder(generator: nn.Module, path: Path) -> None:
    _onnx_export(generator.eval(), torch.zeros(1, N_DETAIL_INPUT), path, [DETAIL_INPUT_NAME], [DETAIL_OUTPUT_NAME])


def encoder_difference(networks: dict[str, nn.Module], path: Path, seed: int = 0) -> float:
    """Max abs difference between ONNX Runtime and torch over all outputs, on random images in [0, 1]."""
    images = np.random.default_rng(seed).random((CHECK_BATCH, 3, INPUT_SIZE, INPUT_SIZE), dtype=np.float32)
    onnx_outputs = Encoder.load(path, threads=0, provider_list=["CPUExecutionProvider"])(images)
    with torch.no_grad():
        torch_outputs = ContractEncoder(networks["E_flame"], networks["E_detail"]).eval()(torch.from_numpy(images))
    return max(float(np.abs(onnx_outputs[name] - value.numpy()).max()) for name, value in zip(OUTPUTS, torch_outputs))


def detail_decoder_difference(generator: nn.Module, path: Path, seed: int = 0) -> float:
    """Max abs difference between ONNX Runtime and torch on random codes (standard normal)."""
    codes = np.random.default_rng(seed).standard_normal((CHECK_BATCH, N_DETAIL_INPUT), dtype=np.float32)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (onnx_maps,) = session.run([DETAIL_OUTPUT_NAME], {DETAIL_INPUT_NAME: codes})
    with torch.no_grad():
        torch_maps = generator(torch.from_numpy(codes)).numpy()
    return float(np.abs(onnx_maps - torch_maps).max())


def random_deca_networks(seed: int = 0) -> dict[str, nn.Module]:
    """DECA's networks with random weights of a trained network's scale (see deca_arch.randomize)."""
    networks = build_deca()
    randomize(networks, seed)
    return networks


def random_deca_checkpoint(path: Path, seed: int = 0) -> Path:
    """Write a checkpoint with DECA's layout (E_flame, E_detail, D_detail state_dicts) and random weights."""
    networks = random_deca_networks(seed)
    torch.save({key: networks[key].state_dict() for key in CHECKPOINT_KEYS}, path)
    return Path(path)


def export_random_deca_encoder(out_path: Path, seed: int = 0) -> Path:
    """A DECA-sized encoder ONNX (ResNet-50 x 2, random weights) meeting the contract, for benchmarks."""
    export_encoder(random_deca_networks(seed), Path(out_path))
    return Path(out_path)
