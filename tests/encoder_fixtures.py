"""Small ONNX models made in the tests: one that meets the encoder contract (named or DECA's packed
layout), one that misses it, one that outputs NaN; and model packs around them."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import torch
from torch import nn

from vtfset.encoder.contract import OUTPUTS, PACKED_ORDER, PACKED_WIDTH
from vtfset.packs import write_pack
from vtfset.heads.standin import ASSET_DIR, STANDIN_ASSET


class TinyEncoder(nn.Module):
    def __init__(self, widths: dict[str, int], nan_after: int | None = None):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, 8, 7, stride=8), nn.ReLU(), nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.heads = nn.ModuleDict({k: nn.Linear(8, w) for k, w in widths.items()})
        self.nan_after = nan_after

    def forward(self, image):
        f = self.stem(image)
        outs = []
        for name, head in self.heads.items():
            y = head(f)
            if self.nan_after is not None:
                # NaN for every frame whose mean brightness exceeds the threshold: data-dependent.
                y = torch.where(image.mean(dim=(1, 2, 3), keepdim=False)[:, None] > self.nan_after,
                                torch.full_like(y, float("nan")), y)
            outs.append(y)
        return tuple(outs)


def export(model: nn.Module, names: list[str], path: Path, dynamic: bool = True, size: int = 224) -> Path:
    torch.manual_seed(0)
    x = torch.rand(2, 3, size, size)
    axes = {"image": {0: "N"}, **{n: {0: "N"} for n in names}} if dynamic else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model.eval(), (x,), str(path), input_names=["image"], output_names=names,
                          dynamic_axes=axes, opset_version=17, dynamo=False)
    return path


def named_encoder(path: Path, nan_after: float | None = None) -> Path:
    torch.manual_seed(0)
    return export(TinyEncoder(OUTPUTS, nan_after), list(OUTPUTS), path)


def packed_encoder(path: Path, order: tuple[str, ...] = PACKED_ORDER) -> Path:
    """The named encoder's twin in DECA's packed layout: its `flame` head stacks the named heads in
    `order`, so a correct adapter gives the named encoder's values exactly."""
    torch.manual_seed(0)
    named = TinyEncoder(OUTPUTS)
    packed = TinyEncoder({"flame": PACKED_WIDTH, "code": OUTPUTS["detail"]})
    packed.stem.load_state_dict(named.stem.state_dict())
    with torch.no_grad():
        packed.heads["flame"].weight.copy_(torch.cat([named.heads[k].weight for k in order]))
        packed.heads["flame"].bias.copy_(torch.cat([named.heads[k].bias for k in order]))
        packed.heads["code"].load_state_dict(named.heads["detail"].state_dict())
    return export(packed, ["flame", "code"], path)


class _Narrowed(nn.Module):
    """The named encoder with its `shape` output cut to 7 columns by a width computed from the batch
    size at run time, which no shape inference can see through."""

    def __init__(self) -> None:
        super().__init__()
        self.inner = TinyEncoder(OUTPUTS)

    def forward(self, image):
        outs = list(self.inner(image))
        i = list(OUTPUTS).index("shape")
        width = image.shape[0] * 0 + 7
        outs[i] = outs[i][:, :width]
        return tuple(outs)


def lying_encoder(path: Path) -> Path:
    """Declares the contract's shapes, but its `shape` output is really 7 wide: only running it shows."""
    import onnx

    torch.manual_seed(0)
    export(_Narrowed(), list(OUTPUTS), path)
    model = onnx.load(str(path))
    output = next(o for o in model.graph.output if o.name == "shape")
    output.type.tensor_type.shape.dim[1].dim_value = OUTPUTS["shape"]
    onnx.save(model, str(path))
    return path


def bad_encoder(path: Path) -> Path:
    """Misses the contract: exp has 10 values, no detail output, fixed batch."""
    widths = {k: (10 if k == "exp" else v) for k, v in OUTPUTS.items() if k != "detail"}
    torch.manual_seed(0)
    return export(TinyEncoder(widths), list(widths), path, dynamic=False)


def make_pack(folder: Path, encoder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(encoder, folder / "encoder.onnx")
    shutil.copy(ASSET_DIR / "standin_detail_v1.onnx", folder / "detail.onnx")
    shutil.copy(STANDIN_ASSET, folder / "head.npz")
    shutil.copy(ASSET_DIR / "mesh_embedding.npz", folder / "mesh_embedding.npz")  # the same head's
    write_pack(folder, "standin", "test-pack", "0", {"encoder": "encoder.onnx", "detail_decoder": "detail.onnx",
                                                     "head": "head.npz", "mesh_embedding": "mesh_embedding.npz"})
    return folder




def greedy_encoder(path: Path, side: int = 16384) -> Path:
    """The named encoder, but each run also fills an N x side x side float tensor (2 GiB for two
    frames at the default) whose size comes from the batch at run time, so no load-time check sees it."""
    import numpy as np
    import onnx
    from onnx import helper, numpy_helper

    named_encoder(path)
    model = onnx.load(str(path))
    graph = model.graph
    for node in graph.node:
        node.output[:] = ["shape_raw" if o == "shape" else o for o in node.output]
    graph.initializer.extend([numpy_helper.from_array(np.array([0], np.int64), "g_zero"),
                              numpy_helper.from_array(np.array([1], np.int64), "g_one"),
                              numpy_helper.from_array(np.array([side, side], np.int64), "g_side"),
                              numpy_helper.from_array(np.array([1, 2], np.int64), "g_axes"),
                              numpy_helper.from_array(np.array(0, np.float32), "g_nothing")])
    graph.node.extend([
        helper.make_node("Shape", ["image"], ["g_shape"]),
        helper.make_node("Slice", ["g_shape", "g_zero", "g_one"], ["g_n"]),
        helper.make_node("Concat", ["g_n", "g_side"], ["g_dims"], axis=0),
        helper.make_node("ConstantOfShape", ["g_dims"], ["g_big"],
                         value=numpy_helper.from_array(np.array([1], np.float32))),
        helper.make_node("ReduceSum", ["g_big", "g_axes"], ["g_sum"], keepdims=0),
        helper.make_node("Unsqueeze", ["g_sum", "g_one"], ["g_col"]),
        helper.make_node("Mul", ["g_col", "g_nothing"], ["g_zeros"]),
        helper.make_node("Add", ["shape_raw", "g_zeros"], ["shape"]),
    ])
    onnx.save(model, str(path))
    return path
