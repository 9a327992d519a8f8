"""The trainer's configuration: one typed dataclass tree with the defaults in one place, and the
named presets `tiny` (minutes on 2 CPU cores) and `paper` (the paper's sizes, for a GPU).

A config can also be read from a TOML file (pipelines/train-*.toml): its tables mirror the
dataclasses, and any key left out keeps the default of the preset named by `base` (default tiny).
"""

from __future__ import annotations

import math

import tomllib
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any

from vtfset.trainer.errors import TrainerError


@dataclass(frozen=True)
class FeatureConfig:
    """Log-mel audio features, one vector per video frame (see features.py for the alignment)."""

    sample_rate: int = 16000
    fps: float = 30.0
    n_mels: int = 80
    n_fft: int = 512  # 32 ms: about one 30 fps frame period, so one STFT frame covers one video frame
    hop_length: int = 160  # 10 ms STFT grid, interpolated to the frame timestamps
    f_min: float = 20.0
    f_max: float = 8000.0
    log_floor: float = 1e-5  # log(max(mel power, floor)): silence maps to a finite value


@dataclass(frozen=True)
class VQConfig:
    """One VQ-VAE (pose or mouth): transformer encoder/decoder over a window of frames."""

    d_model: int = 64
    layers: int = 2
    heads: int = 4
    ff_mult: int = 4
    dropout: float = 0.0
    codebook_size: int = 256  # K
    code_dim: int = 64
    beta: float = 0.25  # commitment weight (the paper's beta)
    ema: bool = False  # EMA codebook updates instead of the codebook loss term
    ema_decay: float = 0.99
    dead_code_reset: bool = True  # codes unused for an epoch restart at random encoder outputs


@dataclass(frozen=True)
class TransformerConfig:
    """The window transformer (or, for the w/o WinT. ablation, the frame-causal one)."""

    d_model: int = 128
    layers: int = 3
    heads: int = 4
    ff_mult: int = 4
    dropout: float = 0.1
    coefficient_weight: float = 1.0  # eq. 14: MSE on the decoded coefficients
    latent_weight: float = 1.0  # eq. 15: MSE on the latents


@dataclass(frozen=True)
class OptimConfig:
    epochs: int = 20
    batch_size: int = 64
    learning_rate: float = 1e-3
    # Step decay (the paper: Adam with the rate decayed during training): multiply by gamma every step_epochs.
    lr_step_epochs: int = 0  # 0: constant rate
    lr_gamma: float = 0.5
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    # A checkpoint after every this many epochs (and after the last): an interrupted run resumes
    # from the latest. A small model's epoch can take less time than saving it, so a run of many
    # short epochs checkpoints less often.
    checkpoint_every: int = 1


@dataclass(frozen=True)
class TrainConfig:
    name: str = "tiny"
    seed: int = 0
    window: int = 12  # w: frames per window
    disentangled: bool = True  # two VQ-VAEs (pose, mouth); False: one over all 184 channels (w/o Dis.)
    model: str = "window"  # "window" (the paper) or "frame" (frame-by-frame causal, w/o WinT.)
    frame_context: int = 24  # frames of context of the frame-causal ablation
    # The detail code's per-clip mean is identity (static wrinkles), not motion: the audio cannot
    # tell it. True: training sees each clip's detail with its own mean replaced by the training
    # mean, so the mouth codebook spends no codes on identities; predictions vary around the mean.
    detail_identity_removed: bool = True
    features: FeatureConfig = field(default_factory=FeatureConfig)
    vqvae: VQConfig = field(default_factory=VQConfig)
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    vqvae_optim: OptimConfig = field(default_factory=lambda: OptimConfig(epochs=80, learning_rate=2e-3))
    transformer_optim: OptimConfig = field(default_factory=lambda: OptimConfig(epochs=80, learning_rate=1e-3))
    amp: bool = True  # bfloat16 autocast, used only on CUDA

    def __post_init__(self) -> None:
        if self.model not in ("window", "frame"):
            raise TrainerError(f"config {self.name!r}: model must be 'window' or 'frame', got {self.model!r}")
        if self.window < 1 or self.frame_context < 1:
            raise TrainerError(f"config {self.name!r}: window and frame_context must be positive")
        for section in ("vqvae_optim", "transformer_optim"):
            optim = getattr(self, section)
            for key, value, ok, expected in (
                    ("epochs", optim.epochs, optim.epochs >= 1, "at least 1"),
                    ("batch_size", optim.batch_size, optim.batch_size >= 1, "at least 1"),
                    ("learning_rate", optim.learning_rate, 0 < optim.learning_rate < math.inf, "a positive number"),
                    ("lr_step_epochs", optim.lr_step_epochs, optim.lr_step_epochs >= 0, "0 (off) or more"),
                    ("lr_gamma", optim.lr_gamma, 0 < optim.lr_gamma <= 1, "in (0, 1]"),
                    ("weight_decay", optim.weight_decay, 0 <= optim.weight_decay < math.inf, "0 or more"),
                    ("grad_clip", optim.grad_clip, 0 < optim.grad_clip < math.inf, "a positive number"),
                    ("checkpoint_every", optim.checkpoint_every, optim.checkpoint_every >= 1, "at least 1")):
                if not ok:  # also refuses NaN, which compares false with everything
                    raise TrainerError(f"config {self.name!r}: {section}.{key} = {value!r}: expected {expected}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _paper() -> TrainConfig:
    big_vq = VQConfig(d_model=256, layers=12, heads=8, code_dim=256, dropout=0.1)
    return TrainConfig(
        name="paper", vqvae=big_vq,
        transformer=TransformerConfig(d_model=256, layers=12, heads=8, dropout=0.1),
        # The paper trains with Adam at 1e-4 and batch 64; its step decay is taken as halving every 50 epochs.
        vqvae_optim=OptimConfig(epochs=200, batch_size=64, learning_rate=1e-4, lr_step_epochs=50),
        transformer_optim=OptimConfig(epochs=200, batch_size=64, learning_rate=1e-4, lr_step_epochs=50))


PRESETS: dict[str, TrainConfig] = {
    "tiny": TrainConfig(),
    "paper": _paper(),
}
# The paper's ablations, on top of any preset.
ABLATIONS: dict[str, dict[str, Any]] = {
    "full": {},
    "wo-dis": {"disentangled": False},
    "wo-wint": {"model": "frame"},
    "wo-both": {"disentangled": False, "model": "frame"},
}


def preset(name: str, ablation: str = "full") -> TrainConfig:
    if name not in PRESETS:
        raise TrainerError(f"unknown trainer config {name!r}: expected one of {', '.join(PRESETS)} or a .toml file")
    if ablation not in ABLATIONS:
        raise TrainerError(f"unknown ablation {ablation!r}: expected one of {', '.join(ABLATIONS)}")
    base = PRESETS[name]
    suffix = "" if ablation == "full" else f"-{ablation}"
    return replace(base, name=base.name + suffix, **ABLATIONS[ablation])


def from_dict(data: dict[str, Any], where: str = "config") -> TrainConfig:
    """A TrainConfig from plain values (run.json, TOML); `base` names the preset that fills the gaps."""
    data = dict(data)
    base = preset(str(data.pop("base", "tiny")), str(data.pop("ablation", "full")))
    return _merge(base, data, where)


def load_config(name_or_path: str | Path) -> TrainConfig:
    """A preset name (tiny, paper, tiny-wo-dis, ...) or a TOML file."""
    text = str(name_or_path)
    for ablation in ABLATIONS:
        if ablation != "full" and text.endswith("-" + ablation) and text[: -len(ablation) - 1] in PRESETS:
            return preset(text[: -len(ablation) - 1], ablation)
    if text in PRESETS:
        return preset(text)
    path = Path(text)
    if not path.is_file():
        raise TrainerError(f"trainer config {text!r}: neither a preset ({', '.join(PRESETS)}) nor a readable file")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise TrainerError(f"{path}: not valid TOML ({e})") from None
    return from_dict(data, str(path))


def _merge(base: Any, data: dict[str, Any], where: str) -> Any:
    known = {f.name: f for f in fields(base)}
    changes = {}
    for key, value in data.items():
        if key not in known:
            raise TrainerError(f"{where}: unknown key {key!r}, expected one of {', '.join(known)}")
        current = getattr(base, key)
        if is_dataclass(current):
            if not isinstance(value, dict):
                raise TrainerError(f"{where}: {key} must be a table")
            changes[key] = _merge(current, value, f"{where}.{key}")
        elif isinstance(current, bool) and not isinstance(value, bool):
            raise TrainerError(f"{where}: {key} must be true or false, got {value!r}")
        elif isinstance(current, (int, float)) and not isinstance(current, bool):
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise TrainerError(f"{where}: {key} must be a number, got {value!r}")
            changes[key] = type(current)(value)
        else:
            changes[key] = value
    return replace(base, **changes)
