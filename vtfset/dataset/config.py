"""The readers' and the sample builder's settings. The dataset stages' settings (identity, split,
shard, stats) are sections of the recipe, in vtfset/config.py with every other default.

The shard format's constants (sample rate, array widths, tar conventions) are not settings: they
live in `vtfset.dataset.format` and docs/data-format.md, because a reader must be able to rely on them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from vtfset.config import IdentityConfig, ShardConfig, SplitConfig, StatsConfig  # noqa: F401 - re-exported


@dataclass(frozen=True)
class SampleConfig:
    audio_format: str = "flac"  # "flac" or "wav"
    # Frames vs audio: |audio_samples - round(frames * sample_rate / fps)| may be at most this.
    audio_tolerance: int = 1


@dataclass(frozen=True)
class WindowConfig:
    window: int = 12  # frames per window (the paper's window-based transformer uses 12)
    stride: int = 12  # frames between window starts
    # The clip's tail shorter than a window: padded with zeros and masked, or dropped.
    pad_last: bool = True
    # Per-frame arrays a window carries (any of the npz's N-row arrays).
    arrays: tuple[str, ...] = ("shape", "tex", "exp", "pose", "cam", "light", "detail")


@dataclass(frozen=True)
class ReaderConfig:
    windows: WindowConfig = field(default_factory=WindowConfig)
    shuffle_shards: bool = True
    shuffle_samples: int = 64  # buffer of decoded clips; 0 turns it off
    shuffle_windows: int = 256  # buffer of windows (a clip's windows arrive together); 0: off
    seed: int = 0  # shard and buffer shuffles; each epoch reshuffles from (seed, epoch)
