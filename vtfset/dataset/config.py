"""The dataset stages' settings, one dataclass per concern, every default in one place.

The shard format's constants (sample rate, array widths, tar conventions) are not settings: they
live in `vtfset.dataset.format` and docs/data-format.md, because a reader must be able to rely on them.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class IdentityConfig:
    # A clip is flagged when its identity lies this many within-subject spreads from its subject's.
    flag_distance: float = 4.0
    # The within-subject spread never counts as smaller than this (coefficient units), so that a
    # subject whose clips agree almost exactly (the synthetic truth) does not flag rounding noise.
    spread_floor: float = 0.05
    # With fewer clips the median cannot outvote one wrong clip, so nothing is flagged.
    min_clips: int = 3


@dataclass(frozen=True)
class SplitConfig:
    ratios: dict[str, float] = field(default_factory=lambda: {"train": 0.8, "val": 0.1, "test": 0.1})
    seed: int = 0
    # What the ratios measure: "hours" of speech, "clips" or "subjects".
    balance: str = "hours"


@dataclass(frozen=True)
class SampleConfig:
    audio_format: str = "flac"  # "flac" or "wav"
    # Frames vs audio: |audio_samples - round(frames * sample_rate / fps)| may be at most this.
    audio_tolerance: int = 1


@dataclass(frozen=True)
class ShardConfig:
    # A shard is closed before a sample would take it past this size (a larger sample gets a shard
    # of its own). WebDataset's authors suggest 100 MB to 1 GB: large enough for sequential reads,
    # small enough to shuffle and to split across nodes and workers.
    target_bytes: int = 256 * 2**20
    max_samples: int | None = None
    # Clips are laid into shards in an order drawn from their keys and this seed, so that a shard
    # mixes subjects while a rebuild gives the same bytes.
    order_seed: int = 0
    # QA: rejected clips never enter a shard; clips nobody reviewed enter unless this is False.
    include_unreviewed: bool = True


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


@dataclass(frozen=True)
class StatsConfig:
    # A clip "moves" in a column of Table 1 when its motion spans at least this much.
    moving_degrees: float = 1.0  # jaw opening range, head rotation range
    moving_detail: float = 1e-3  # std over frames of the detail code, averaged over its 128 values
    histogram_bins: int = 20
