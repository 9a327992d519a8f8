"""The stand-in detail decoder: DECA's detail-decoder I/O, made from a seed, shipped as ONNX.

DECA's detail decoder maps (jaw pose 3, expression 50, detail code 128) to a UV displacement map
for wrinkles, tanh-bounded to +-0.01. This one keeps that interface and scale with a small fixed
network that is not trained: the input drives the amplitudes of a few wrinkle-like patterns laid
out on the stand-in head's UV map (forehead lines, frown lines, crow's feet, nasolabial folds, lip
lines, skin texture), partly through a fixed expression-to-wrinkle wiring (raising the brows
creases the forehead, a smile deepens the nasolabial folds) and partly through a random layer.

    decoder = DetailDecoder()                              # the shipped vtfset/assets/standin_detail_v1.onnx
    maps = decoder.decode(jaw, exp, detail)                # N x 1 x 256 x 256, metres along the normal
    offsets = sample_uv_map(maps, vertex_uv(model))        # N x V, per-vertex displacement
"""

from __future__ import annotations

import io
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vtfset.heads.layout import N_EXPRESSION
from vtfset.heads.model import HeadModel
from vtfset.heads.standin import ASSET_DIR, EXPRESSION_NAMES
from vtfset.heads.standin_build import Shell, StandinConfig

DETAIL_DECODER_ASSET = ASSET_DIR / "standin_detail_v1.onnx"
N_JAW = 3
N_DETAIL = 128
N_INPUT = N_JAW + N_EXPRESSION + N_DETAIL  # 181, DECA's order: jaw, expression, detail code
INPUT_NAME = "code"
OUTPUT_NAME = "displacement"
DISPLACEMENT_LIMIT = 0.01  # DECA's tanh * 0.01


@dataclass(frozen=True)
class DetailConfig:
    seed: int = 20240602
    map_size: int = 256
    pattern_size: int = 64  # patterns are drawn at this size and upsampled bilinearly
    hidden: int = 64
    random_gain: float = 0.12  # pre-tanh amplitude from the random layer for unit-variance input
    weight_step: float = 2.0**-16  # weights rounded to this grid: identical on every CPU


# (pattern, expression component, gain): which expressions crease which pattern.
_WIRING = (
    ("forehead", "brows_raise", 0.5),
    ("forehead", "inner_brows_raise", 0.3),
    ("frown", "brows_lower", 0.5),
    ("crows_feet", "smile", 0.3),
    ("crows_feet", "squint", 0.4),
    ("nasolabial", "smile", 0.5),
    ("nasolabial", "cheeks_raise", 0.3),
    ("lip_lines", "pucker", 0.4),
    ("lip_lines", "lips_press", 0.2),
    ("chin", "chin_raise", 0.4),
)
_PATTERNS = ("forehead", "frown", "crows_feet", "nasolabial", "lip_lines", "chin")
N_TEXTURE_PATTERNS = 10  # random skin texture, driven by the detail code only


def wrinkle_patterns(config: DetailConfig = DetailConfig(), head: StandinConfig = StandinConfig()) -> np.ndarray:
    """The decoder's patterns, P x pattern_size x pattern_size, in the stand-in's UV layout (row 0 = v 1)."""
    rng = np.random.default_rng(config.seed)
    shell = Shell(head)
    size = config.pattern_size
    # Longitude and latitude of each texel centre, by inverting the shell's UV map on a fine grid.
    lon_grid = np.linspace(-180.0, 180.0, 2001)
    lat_grid = np.linspace(-90.0, 90.0, 1001)
    u_of_lon = shell.uv(lon_grid, np.zeros_like(lon_grid))[:, 0]
    v_of_lat = shell.uv(np.zeros_like(lat_grid), lat_grid)[:, 1]
    u = (np.arange(size) + 0.5) / size
    v = 1 - (np.arange(size) + 0.5) / size
    lon = np.interp(u, u_of_lon, lon_grid)[None, :].repeat(size, 0)
    lat = np.interp(v, v_of_lat, lat_grid)[:, None].repeat(size, 1)

    def window(centre, radii):
        d2 = ((lon - centre[0]) / radii[0]) ** 2 + ((lat - centre[1]) / radii[1]) ** 2
        return np.clip(1 - d2, 0, None) ** 2

    ex, ey, m, w = head.eye_longitude, head.eye_latitude, head.mouth_latitude, head.mouth_half_width
    patterns = {
        "forehead": window((0.0, ey + 20.0), (32.0, 9.0)) * np.cos(2 * np.pi * lat / 5.0),
        "frown": window((0.0, ey + 8.0), (7.0, 6.0)) * np.cos(2 * np.pi * lon / 4.0),
        "crows_feet": sum(window((s * (ex + 12.0), ey), (7.0, 7.0))
                          * np.cos(2 * np.pi * np.arctan2(lat - ey, lon - s * (ex + 12.0)) * 3 / np.pi)
                          for s in (-1, 1)),
        "nasolabial": sum(-np.exp(-0.5 * ((lon - s * (w + 3.0 + 0.25 * (lat - m))) / 2.0) ** 2)
                          * window((s * (w + 4.0), m + 8.0), (12.0, 12.0)) for s in (-1, 1)),
        "lip_lines": window((0.0, m), (w + 4.0, 7.0)) * np.cos(2 * np.pi * lon / 4.0),
        "chin": window((0.0, m - 12.0), (12.0, 6.0)) * np.cos(2 * np.pi * (lon + lat) / 6.0),
    }
    stack = [patterns[name] for name in _PATTERNS]
    face = window((0.0, -5.0), (70.0, 55.0))
    for _ in range(N_TEXTURE_PATTERNS):
        noise = rng.normal(size=(size, size))
        # A cheap band-pass: differences of box-smoothed noise, so texture is fine but not pixel noise.
        smooth = (noise + np.roll(noise, 1, 0) + np.roll(noise, 1, 1) + np.roll(noise, (1, 1), (0, 1))) / 4
        stack.append(face * (smooth - smooth.mean()) / smooth.std())
    return np.stack(stack)


def decoder_weights(config: DetailConfig = DetailConfig()) -> dict[str, np.ndarray]:
    """The network's weights, float32, rounded to config.weight_step."""
    rng = np.random.default_rng(config.seed + 1)
    patterns = wrinkle_patterns(config)
    n_patterns = len(patterns)
    w1 = rng.normal(0, 1 / np.sqrt(N_INPUT), (config.hidden, N_INPUT))
    b1 = rng.normal(0, 0.1, config.hidden)
    w2 = rng.normal(0, config.random_gain / np.sqrt(config.hidden), (n_patterns, config.hidden))
    wiring = np.zeros((n_patterns, N_EXPRESSION))
    for pattern, expression, gain in _WIRING:
        wiring[_PATTERNS.index(pattern), EXPRESSION_NAMES.index(expression)] = gain
    step = config.weight_step
    q = lambda a: (np.round(np.asarray(a, dtype=np.float64) / step) * step).astype(np.float32)  # noqa: E731
    return {"hidden.weight": q(w1), "hidden.bias": q(b1), "mix.weight": q(w2), "wiring.weight": q(wiring),
            "patterns": q(patterns.reshape(n_patterns, -1))}


def build_torch_decoder(config: DetailConfig = DetailConfig()):
    """The decoder as a torch module (for export, and for differentiable use in training)."""
    import torch
    from torch import nn

    weights = decoder_weights(config)

    class StandinDetailDecoder(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            n_patterns = weights["patterns"].shape[0]
            self.hidden = nn.Linear(N_INPUT, config.hidden)
            self.mix = nn.Linear(config.hidden, n_patterns, bias=False)
            self.wiring = nn.Linear(N_EXPRESSION, n_patterns, bias=False)
            self.register_buffer("patterns", torch.zeros(n_patterns, config.pattern_size**2))

        def forward(self, code: torch.Tensor) -> torch.Tensor:
            expression = code[:, N_JAW : N_JAW + N_EXPRESSION]
            amplitudes = self.mix(torch.tanh(self.hidden(code))) + self.wiring(expression)
            size = config.pattern_size
            small = (amplitudes @ self.patterns).reshape(-1, 1, size, size)
            full = nn.functional.interpolate(small, size=(config.map_size, config.map_size), mode="bilinear",
                                             align_corners=False)
            return DISPLACEMENT_LIMIT * torch.tanh(full)

    module = StandinDetailDecoder()
    with torch.no_grad():
        module.patterns.copy_(torch.from_numpy(weights["patterns"]))
        for name in ("hidden.weight", "hidden.bias", "mix.weight", "wiring.weight"):
            module.get_parameter(name).copy_(torch.from_numpy(weights[name]))
    return module.eval()


def export_detail_decoder(config: DetailConfig = DetailConfig()) -> bytes:
    """The decoder as ONNX bytes (opset 17, dynamic batch), exported with torch's TorchScript exporter."""
    import torch

    module = build_torch_decoder(config)
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        # The TorchScript exporter is deprecated in favour of dynamo; it is kept because it exports
        # this plain graph deterministically and without extra dependencies.
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(module, (torch.zeros(1, N_INPUT),), buffer, input_names=[INPUT_NAME],
                          output_names=[OUTPUT_NAME], dynamic_axes={INPUT_NAME: {0: "n"}, OUTPUT_NAME: {0: "n"}},
                          opset_version=17, dynamo=False)
    return buffer.getvalue()


def write_detail_decoder(folder: str | os.PathLike[str] = ASSET_DIR, config: DetailConfig = DetailConfig()) -> Path:
    path = Path(folder) / DETAIL_DECODER_ASSET.name
    path.write_bytes(export_detail_decoder(config))
    return path


class DetailDecoder:
    """Runs a detail-decoder ONNX (DECA's I/O) with ONNX Runtime on the CPU."""

    def __init__(self, path: str | os.PathLike[str] = DETAIL_DECODER_ASSET, threads: int = 1) -> None:
        import onnxruntime

        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self.input_name = self.session.get_inputs()[0].name

    def decode(self, jaw: np.ndarray, exp: np.ndarray, detail: np.ndarray) -> np.ndarray:
        """UV displacement maps, N x 1 x H x W, for jaw N x 3, exp N x 50, detail N x 128."""
        code = np.concatenate([np.asarray(a, dtype=np.float32) for a in (jaw, exp, detail)], axis=1)
        if code.ndim != 2 or code.shape[1] != N_INPUT:
            raise ValueError(f"jaw, exp and detail must be N x {N_JAW}, {N_EXPRESSION}, {N_DETAIL}; got {code.shape}")
        return self.session.run(None, {self.input_name: code})[0]


def vertex_uv(model: HeadModel) -> np.ndarray:
    """One texture coordinate per vertex (V x 2): where a seam splits a vertex, any of its coordinates."""
    if model.uv is None:
        raise ValueError(f"{model.name} has no UV map")
    uv = np.zeros((model.n_vertices, 2))
    uv[model.faces.ravel()] = model.uv.coords[model.uv.faces.ravel()]
    return uv


def sample_uv_map(maps: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples (N x P) of maps (N x 1 x H x W) at texture coordinates uv (P x 2, v up)."""
    _, _, height, width = maps.shape
    x = np.clip(uv[:, 0] * width - 0.5, 0, width - 1)
    y = np.clip((1 - uv[:, 1]) * height - 0.5, 0, height - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, width - 1), np.minimum(y0 + 1, height - 1)
    fx, fy = x - x0, y - y0
    m = maps[:, 0]
    top = m[:, y0, x0] * (1 - fx) + m[:, y0, x1] * fx
    bottom = m[:, y1, x0] * (1 - fx) + m[:, y1, x1] * fx
    return top * (1 - fy) + bottom * fy
