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
        for key, value, ok, expected in self._ranges():
            if not ok:  # also refuses NaN, which compares false with everything
                raise TrainerError(f"config {self.name!r}: {key} = {value!r}: expected {expected}")

    def _ranges(self):
        """(key, value, whether it is allowed, what is) for every numeric setting: a value outside
        these would be a traceback (or NaN weights) minutes into training rather than one line."""
        def positive(section, key, value):
            return f"{section}{key}", value, 0 < value < math.inf, "a positive number"

        def count(section, key, value, least=1, most=None):
            ok = isinstance(value, int) and value >= least and (most is None or value <= most)
            return f"{section}{key}", value, ok, f"a whole number from {least}" + (f" to {most}" if most else " up")

        def share(section, key, value, top=1, closed=False):
            ok = 0 <= value <= top if closed else 0 <= value < top
            return f"{section}{key}", value, ok, f"in [0, {top}{']' if closed else ')'}"

        yield count("", "window", self.window, 1, 1024)
        yield count("", "frame_context", self.frame_context, 1, 1024)
        yield count("", "seed", self.seed, 0, 2**63 - 1)
        f = self.features
        yield count("features.", "sample_rate", f.sample_rate, 1000, 192000)
        yield positive("features.", "fps", f.fps)
        yield count("features.", "n_mels", f.n_mels, 1, 512)
        yield count("features.", "n_fft", f.n_fft, 16, 1 << 16)
        yield count("features.", "hop_length", f.hop_length, 1, 1 << 16)
        yield "features.f_max", f.f_max, 0 <= f.f_min < f.f_max <= f.sample_rate / 2, \
            f"above f_min ({f.f_min}) and at most half the sample rate ({f.sample_rate / 2:g})"
        yield positive("features.", "log_floor", f.log_floor)
        for name, net in (("vqvae", self.vqvae), ("transformer", self.transformer)):
            section = f"{name}."
            yield count(section, "d_model", net.d_model, 1, 8192)
            yield count(section, "layers", net.layers, 1, 256)
            yield count(section, "heads", net.heads, 1, 256)
            yield (f"{section}heads", net.heads, net.d_model % max(net.heads, 1) == 0,
                   f"a divisor of d_model ({net.d_model})")
            yield count(section, "ff_mult", net.ff_mult, 1, 64)
            yield share(section, "dropout", net.dropout)
        v = self.vqvae
        yield count("vqvae.", "codebook_size", v.codebook_size, 2, 1 << 16)
        yield count("vqvae.", "code_dim", v.code_dim, 1, 8192)
        yield share("vqvae.", "beta", v.beta, math.inf)
        yield share("vqvae.", "ema_decay", v.ema_decay)
        t = self.transformer
        yield share("transformer.", "coefficient_weight", t.coefficient_weight, math.inf)
        yield share("transformer.", "latent_weight", t.latent_weight, math.inf)
        for section in ("vqvae_optim", "transformer_optim"):
            o = getattr(self, section)
            yield count(f"{section}.", "epochs", o.epochs)
            yield count(f"{section}.", "batch_size", o.batch_size, 1, 1 << 20)
            yield positive(f"{section}.", "learning_rate", o.learning_rate)
            yield count(f"{section}.", "lr_step_epochs", o.lr_step_epochs, 0)
            yield f"{section}.lr_gamma", o.lr_gamma, 0 < o.lr_gamma <= 1, "in (0, 1]"
            yield share(f"{section}.", "weight_decay", o.weight_decay, math.inf)
            yield positive(f"{section}.", "grad_clip", o.grad_clip)
            yield count(f"{section}.", "checkpoint_every", o.checkpoint_every)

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
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise TrainerError(f"{path}: not a text config (byte {e.start} is not UTF-8); expected a TOML file") from None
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
            if isinstance(current, int) and isinstance(value, float) and not value.is_integer():  # nan, inf, 1.5
                raise TrainerError(f"{where}: {key} = {value!r}: expected a whole number")
            changes[key] = type(current)(value)
        else:
            changes[key] = value
    return replace(base, **changes)
