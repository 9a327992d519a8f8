"""The trainer's configuration: one tree of config sections with the defaults in one place, and the
named presets `tiny` (minutes on 2 CPU cores) and `paper` (the paper's sizes, for a GPU).

The sections are declared as the recipe's are (vtfset/settings.py: pydantic dataclasses, strict,
each key with its help and range), so every config is checked when made, `dataclasses.replace`
included. A config can also be read from a TOML file (pipelines/train-*.toml): its tables mirror the
sections, and any key left out keeps the value of the preset named by `base` (default tiny).
"""

from __future__ import annotations

import tomllib
from dataclasses import asdict, field, replace
from pathlib import Path
from typing import Any

from vtfset.config import build, markdown_reference as config_table
from vtfset.settings import ConfigError, section, setting
from vtfset.trainer.errors import TrainerError

RUN_FILE = "run.json"  # what makes a folder a training run: its config (vtfset/trainer/checkpoint.py)


@section
class FeatureConfig:
    """Log-mel audio features, one vector per video frame (see features.py for the alignment)."""

    sample_rate: int = setting(16000, "audio sample rate the features are computed at (Hz)", min=1000, max=192000)
    fps: float = setting(30.0, "video frame rate: one feature vector per frame", above=0.0)
    n_mels: int = setting(80, "mel bands of a feature vector", min=1, max=512)
    n_fft: int = setting(512, "STFT window in samples (32 ms: about one 30 fps frame period, so one STFT frame "
                              "covers one video frame)", min=16, max=1 << 16)
    hop_length: int = setting(160, "STFT hop in samples (10 ms), interpolated to the frame timestamps", min=1,
                              max=1 << 16)
    f_min: float = setting(20.0, "lowest frequency of the mel bands (Hz)", min=0.0)
    f_max: float = setting(8000.0, "highest frequency of the mel bands (Hz): above f_min, at most half the sample "
                                   "rate")
    log_floor: float = setting(1e-5, "log(max(mel power, floor)): silence maps to a finite value", above=0.0)

    def _check(self, where: str) -> None:
        if not self.f_min < self.f_max <= self.sample_rate / 2:
            raise ConfigError(f"{where}f_max: got {self.f_max!r}, expected above f_min ({self.f_min}) and at most "
                              f"half the sample rate ({self.sample_rate / 2:g})")


def _check_heads(net: VQConfig | TransformerConfig, where: str) -> None:
    """Attention splits d_model evenly among the heads."""
    if net.d_model % net.heads:
        raise ConfigError(f"{where}heads: got {net.heads}, expected a divisor of d_model ({net.d_model})")


@section
class VQConfig:
    """One VQ-VAE (pose or mouth): transformer encoder/decoder over a window of frames."""

    d_model: int = setting(64, "width of the encoder and the decoder", min=1, max=8192)
    layers: int = setting(2, "transformer layers of the encoder, and of the decoder", min=1, max=256)
    heads: int = setting(4, "attention heads (a divisor of d_model)", min=1, max=256)
    ff_mult: int = setting(4, "feed-forward width, in multiples of d_model", min=1, max=64)
    dropout: float = setting(0.0, "dropout probability", min=0.0, below=1.0)
    codebook_size: int = setting(256, "codes in the codebook (K)", min=2, max=1 << 16)
    code_dim: int = setting(64, "width of a code", min=1, max=8192)
    beta: float = setting(0.25, "commitment weight (the paper's beta)", min=0.0)
    ema: bool = setting(False, "EMA codebook updates instead of the codebook loss term")
    ema_decay: float = setting(0.99, "decay of the EMA codebook updates", min=0.0, below=1.0)
    dead_code_reset: bool = setting(True, "codes unused for an epoch restart at random encoder outputs")

    _check = _check_heads


@section
class TransformerConfig:
    """The window transformer (or, for the w/o WinT. ablation, the frame-causal one)."""

    d_model: int = setting(128, "width of the transformer", min=1, max=8192)
    layers: int = setting(3, "transformer layers", min=1, max=256)
    heads: int = setting(4, "attention heads (a divisor of d_model)", min=1, max=256)
    ff_mult: int = setting(4, "feed-forward width, in multiples of d_model", min=1, max=64)
    dropout: float = setting(0.1, "dropout probability", min=0.0, below=1.0)
    coefficient_weight: float = setting(1.0, "weight of the MSE on the decoded coefficients (eq. 14)", min=0.0)
    latent_weight: float = setting(1.0, "weight of the MSE on the latents (eq. 15)", min=0.0)

    _check = _check_heads


@section
class OptimConfig:
    """One training stage's optimiser (AdamW) and schedule."""

    epochs: int = setting(20, "epochs of the stage", min=1)
    batch_size: int = setting(64, "examples of an optimiser step", min=1, max=1 << 20)
    learning_rate: float = setting(1e-3, "AdamW's learning rate", above=0.0)
    # Step decay (the paper: Adam with the rate decayed during training).
    lr_step_epochs: int = setting(0, "multiply the rate by lr_gamma every this many epochs; 0: a constant rate",
                                  min=0)
    lr_gamma: float = setting(0.5, "factor of the step decay", above=0.0, max=1.0)
    weight_decay: float = setting(0.0, "AdamW's weight decay (0: Adam)", min=0.0)
    grad_clip: float = setting(1.0, "gradient norm clipped to this", above=0.0)
    # A small model's epoch can take less time than saving it, so a run of many short epochs
    # checkpoints less often.
    checkpoint_every: int = setting(1, "a checkpoint after every this many epochs (and after the last): an "
                                       "interrupted run resumes from the latest", min=1)


@section
class TrainConfig:
    """Every setting of one training run (saved in RUN/run.json)."""

    name: str = setting("tiny", "config name: the run's, printed and in eval reports")
    seed: int = setting(0, "seed of the model's initialisation; each epoch reseeds from (seed, stage, epoch)",
                        min=0, max=2**63 - 1)
    window: int = setting(12, "w: frames per window", min=1, max=1024)
    disentangled: bool = setting(True, "two VQ-VAEs (pose, mouth); false: one over all 184 channels (w/o Dis.)")
    model: str = setting("window", "\"window\" (the paper's window transformer) or \"frame\" (frame-by-frame "
                                   "causal, w/o WinT.)", choices=("window", "frame"))
    frame_context: int = setting(24, "frames of context of the frame-causal ablation", min=1, max=1024)
    # The detail code's per-clip mean is identity (static wrinkles), not motion: the audio cannot
    # tell it. Training on each clip's detail with its own mean replaced by the training mean, the
    # mouth codebook spends no codes on identities; predictions vary around the mean.
    detail_identity_removed: bool = setting(True, "train on each clip's detail code with its own mean replaced by "
                                                  "the training set's")
    features: FeatureConfig = field(default_factory=FeatureConfig)
    vqvae: VQConfig = field(default_factory=VQConfig)
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    vqvae_optim: OptimConfig = field(default_factory=lambda: OptimConfig(epochs=80, learning_rate=2e-3))
    transformer_optim: OptimConfig = field(default_factory=lambda: OptimConfig(epochs=80, learning_rate=1e-3))
    amp: bool = setting(True, "bfloat16 autocast, used only on CUDA")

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
    """A TrainConfig from plain values (run.json, TOML) merged over the preset `base` names (and its
    `ablation`); refused in one line naming `where`, the dotted key, the value and what is allowed."""
    data = dict(data)
    base, ablation = data.pop("base", "tiny"), data.pop("ablation", "full")
    for key, value, names in (("base", base, PRESETS), ("ablation", ablation, ABLATIONS)):
        if not isinstance(value, str) or value not in names:
            raise TrainerError(f"{where}: {key}: got {value!r}, expected one of {', '.join(map(repr, names))}")
    try:
        return build(TrainConfig, _merged(preset(base, ablation).to_dict(), data), f"{where}: ")
    except ConfigError as e:
        raise TrainerError(str(e)) from None


def _merged(base: dict[str, Any], data: dict[str, Any]) -> dict[str, Any]:
    """`data` over `base`, table by table; whatever `data` has that `base` lacks stays, for the
    validation to refuse by name."""
    out = dict(base)
    for key, value in data.items():
        both = isinstance(base.get(key), dict) and isinstance(value, dict)
        out[key] = _merged(base[key], value) if both else value
    return out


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
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise TrainerError(f"{path}: not a text config (byte {e.start} is not UTF-8); expected a TOML file") from None
    except tomllib.TOMLDecodeError as e:
        raise TrainerError(f"{path}: not valid TOML ({e})") from None
    return from_dict(data, str(path))


def markdown_reference() -> str:
    """The key table of docs/trainer.md (tiny's values; a test keeps the two identical)."""
    return config_table(TrainConfig)
