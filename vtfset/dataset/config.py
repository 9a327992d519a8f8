"""The dataset's settings: the dataset stages' own sections of the recipe (identity, split, shard,
stats; their tables in docs/configuration.md), and the readers' and the sample builder's.

The shard format's constants (sample rate, members, array widths, tar conventions) are not
settings: they live in `vtfset.dataset.schema`, `shards` and docs/data-format.md, because a reader
must be able to rely on them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from vtfset.settings import ConfigError, section, setting

from .schema import COEFFICIENTS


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
    arrays: tuple[str, ...] = tuple(COEFFICIENTS)


@dataclass(frozen=True)
class ReaderConfig:
    windows: WindowConfig = field(default_factory=WindowConfig)
    shuffle_shards: bool = True
    shuffle_samples: int = 64  # buffer of decoded clips; 0 turns it off
    shuffle_windows: int = 256  # buffer of windows (a clip's windows arrive together); 0: off
    seed: int = 0  # shard and buffer shuffles; each epoch reshuffles from (seed, epoch)


@section
class IdentityConfig:
    """A subject's identity (shape, tex) from all its clips, and clips far from it flagged."""

    flag_distance: float = setting(4.0, "flag a clip whose identity lies this many within-subject spreads from its "
                                     "subject's (a wrong person or a mislabelled row)", min=0.0, max=1000.0)
    spread_floor: float = setting(0.05, "the within-subject spread never counts as smaller than this (coefficient "
                                     "units), so near-identical clips do not flag rounding noise", min=0.0, max=10.0)
    min_clips: int = setting(3, "fewest clips a subject needs before any is flagged (the median must outvote one)",
                          min=2, max=1000)


@section
class SplitConfig:
    """Subject-disjoint train / val / test, deterministic from the subject ids and the seed; the
    manifest's `split` column pins a subject."""

    train: float = setting(0.8, "share of the dataset in the train split", min=0.0, max=1.0)
    val: float = setting(0.1, "share in the val split", min=0.0, max=1.0)
    test: float = setting(0.1, "share in the test split", min=0.0, max=1.0)
    seed: int = setting(0, "seed of the subjects' order", min=0, max=2**31 - 1)
    balance: str = setting("hours", "what the shares measure", choices=("hours", "clips", "subjects"))

    def ratios(self) -> dict[str, float]:
        return {"train": self.train, "val": self.val, "test": self.test}

    def _check(self, where: str) -> None:
        if self.train + self.val + self.test <= 0:
            raise ConfigError(f"{where}train, val, test: got {self.ratios()}, expected a positive sum")


@section
class ShardConfig:
    """WebDataset shards per split (format: docs/data-format.md)."""

    # WebDataset's authors suggest 100 MB to 1 GB: large enough for sequential reads, small enough
    # to shuffle and to split across nodes and workers.
    target_bytes: int = setting(256 * 2**20, "a shard is closed before a sample would take it past this size",
                             min=2**16, max=2**40)
    max_samples: int = setting(0, "most samples in one shard; 0 = no limit", min=0, max=10**9)
    order_seed: int = setting(0, "seed of the order clips are laid into shards (a shard mixes subjects; a rebuild "
                              "gives the same bytes)", min=0, max=2**31 - 1)
    include_unreviewed: bool = setting(True, "clips no reviewer decided on enter the shards (rejected ones never do)")
    include_video: bool = setting(False, "add each clip's 512 crops as <key>.mp4")
    audio_format: str = setting("flac", "audio member of each sample", choices=("flac", "wav"))
    min_samples: int = setting(1, "fewest clips a split's shards may hold: a rebuild that would leave fewer (the "
                                  "reviewers rejected the rest) fails that split, naming its rejected clips, and "
                                  "writes nothing for it; 0 allows an empty split", min=0, max=10**9)


@section
class StatsConfig:
    """The dataset's statistics: the paper's Table 1 row, per-split counts, histograms."""

    dataset_name: str = setting("vtfset dataset", "the dataset's name in Table 1 and on its card")
    moving_degrees: float = setting(1.0, "a clip moves its jaw / head when the rotation spans at least this (degrees)",
                                 min=0.0, max=180.0)
    moving_detail: float = setting(1e-3, "a clip has detail motion when its detail code's std over frames averages "
                                      "at least this", min=0.0, max=10.0)
    histogram_bins: int = setting(20, "bins of the histograms", min=2, max=1000)
