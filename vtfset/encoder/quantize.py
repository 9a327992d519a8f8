"""An int8 variant of a pack's encoder: onnxruntime's static quantisation (QDQ, per-channel weights),
calibrated on real crops from a workspace, added to the pack as its `encoder_int8` file.

Static, not dynamic: dynamic quantisation leaves convolutions in float on CPU, where nearly all of an
encoder's time goes. The calibration frames are what the encoder will see in production (crops of
the crop stage, resized as the encode stage resizes them), so the activation ranges fit.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Iterator

import numpy as np
import onnx
from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

from .contract import INPUT_NAME, Encoder
from ..packs import ROLES, load_pack, write_pack
from .frames import frames_224

INT8_ROLE = "encoder_int8"


class QuantizeError(ValueError):
    """Nothing to calibrate on, or a calibration that cannot run; the message says what to do."""


class CropFrames(CalibrationDataReader):
    """Batches of 224 crops from a workspace's crop stage, up to `limit` frames, spread over clips."""

    def __init__(self, videos: list[Path], limit: int, batch: int = 8):
        if not videos:
            raise QuantizeError("no finished crops to calibrate on (run the pipeline --until crop)")
        self._batches = self._read(videos, max(1, limit // len(videos)), limit, batch)

    @staticmethod
    def _read(videos: list[Path], per_video: int, limit: int, batch: int) -> Iterator[np.ndarray]:
        taken, pending = 0, []
        for video in videos:
            for i, frame in enumerate(frames_224(video)):
                if i >= per_video or taken >= limit:
                    break
                pending.append(frame)
                taken += 1
                if len(pending) == batch:
                    yield np.stack(pending).astype(np.float32) / 255.0
                    pending = []
        if pending:
            yield np.stack(pending).astype(np.float32) / 255.0

    def get_next(self) -> dict | None:
        batch = next(self._batches, None)
        return None if batch is None else {INPUT_NAME: batch}


_COMPUTE = {"Conv", "Gemm", "MatMul"}


def output_heads(model_path: Path) -> list[str]:
    """The nodes from each graph output, and from each GridSample's sampling grid, back to (and
    including) the last Conv/Gemm/MatMul.

    These stay in float: an encoder's outputs mix ranges that differ by orders of magnitude (shape
    coefficients, radians, a camera scale), and one uint8 scale for a shared output tensor loses
    the small ones — the camera's translation first. A sampling grid (the stand-in cascade's
    FaceAlign) is a position: in uint8 it would move the resampled face by up to a pixel.
    """
    graph = onnx.load(str(model_path), load_external_data=False).graph
    producer = {out: node for node in graph.node for out in node.output}
    # A grid's path goes back to the network layer that made the pose and camera, through the
    # rotation's own matrix products.
    grids = [(node.input[1], {"Conv", "Gemm"}) for node in graph.node if node.op_type == "GridSample"]
    keep, stack = set(), [(o.name, _COMPUTE) for o in graph.output] + grids
    while stack:
        tensor, stops = stack.pop()
        node = producer.get(tensor)
        if node is None or node.name in keep:
            continue
        keep.add(node.name)
        if node.op_type not in stops:
            stack.extend((name, stops) for name in node.input)
    return sorted(keep)


def quantize_pack(pack_dir: Path, crop_videos: list[Path], frames: int = 256) -> Path:
    """Write `encoder_int8.onnx` into the pack, calibrated on frames of the given crop videos, and
    list it in pack.toml; returns its path."""
    if frames < 1:
        raise QuantizeError(f"--frames {frames}: expected at least 1 calibration frame")
    pack = load_pack(pack_dir)
    with tempfile.TemporaryDirectory() as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        # Shape inference and graph folding first, as onnxruntime recommends before quantising.
        quant_pre_process(str(pack.path("encoder")), str(prepared))
        out = Path(tmp) / "int8.onnx"
        quantize_static(str(prepared), str(out), CropFrames(crop_videos, frames), quant_format=QuantFormat.QDQ,
                        per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        nodes_to_exclude=output_heads(prepared))
        Encoder.load(out)  # still meets the contract
        target = pack.root / f"{pack.path('encoder').stem}_int8.onnx"
        shutil.move(out, target)
    files = {role: str(path.relative_to(pack.root)) for role, (path, _) in pack.files.items()}
    files[INT8_ROLE] = target.name
    write_pack(pack.root, pack.kind, pack.name, pack.version, {r: files[r] for r in ROLES if r in files},
               pack.framing)
    return target
