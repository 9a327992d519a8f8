"""The dataset: subject identities, subject-disjoint splits, WebDataset shards, their validation,
statistics and readers (format: docs/data-format.md).

    identity     subject_identity(clips, config) -> subject shape/tex, spread, flagged clips
    split        assign_splits(subjects, ratios, seed) -> {subject: split};  split_sizes(...)
    schema       SAMPLE: the sample's members, arrays, json fields and format version (SampleSpec)
    format       build_sample(meta, audio, arrays, ...) -> {extension: bytes};  decode_sample
    shards       admit_clips (QA gate), write_split, ShardWriter, shard_order, write_index, read_index, shard_paths
    validate     validate(root) -> [Problem]
    stats        dataset_stats(root), to_markdown, dataset_card, write_plots, write_stats
    reader       iter_samples(paths) (plain tarfile), windows(sample), ShardDataset (torch + webdataset)
    from_truth   write_truth_shards(corpus_dir, out_root, ratios, seed): shards of a synth corpus's truth
"""

from .config import (IdentityConfig, ReaderConfig, SampleConfig, ShardConfig, SplitConfig, StatsConfig,
                     WindowConfig)
from .format import SampleError, build_sample, check_key, decode_sample
from .schema import SAMPLE, SampleSpec
from .identity import identity_json, subject_identity
from .reader import iter_samples, windows
from .shards import (ShardInfo, ShardWriter, admit_clips, read_index, shard_order, shard_paths, write_index,
                     write_split)
from .split import SplitError, SubjectInfo, assign_splits, split_sizes
from .stats import dataset_card, dataset_stats, to_markdown, write_stats
from .validate import Problem, validate

__all__ = [
    "IdentityConfig", "ReaderConfig", "SampleConfig", "ShardConfig", "SplitConfig", "StatsConfig", "WindowConfig",
    "SAMPLE", "SampleSpec", "SampleError", "build_sample", "check_key", "decode_sample", "subject_identity", "identity_json", "iter_samples", "windows",
    "ShardInfo", "ShardWriter", "admit_clips", "write_split", "read_index", "shard_order", "shard_paths",
    "write_index", "SplitError",
    "SubjectInfo", "assign_splits", "split_sizes", "dataset_card", "dataset_stats", "to_markdown", "write_stats",
    "Problem", "validate",
]
