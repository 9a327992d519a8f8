"""The trainer's torch IterableDataset over shards, built on the `webdataset` library: windows of
frames with their time-aligned audio (see vtfset.dataset.reader.windows)."""

from __future__ import annotations

import functools
import random
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import torch
import webdataset as wds
from torch.utils.data import IterableDataset

from .config import ReaderConfig, WindowConfig
from .format import decode_sample
from .reader import SampleChecks, resolve_shards, windows


class _Windows:
    """A picklable pipeline stage (DataLoader workers may pickle the pipeline) yielding windows."""

    def __init__(self, config: WindowConfig):
        self.config = config

    def __call__(self, samples: Iterable[dict]) -> Iterator[dict]:
        for sample in samples:
            for window in windows(sample, self.config):
                yield {name: (torch.from_numpy(value) if isinstance(value, np.ndarray) else value)
                       for name, value in window.items()}


class _Decoded:
    """Decodes each raw sample and passes it through the readers' SampleChecks. One per worker: a
    key repeated in shards that two different workers read is not seen here (`vtfset shards
    validate` finds it; iter_samples and the trainer, which read one stream, refuse it)."""

    def __init__(self) -> None:
        self.checks = SampleChecks()

    def __call__(self, raw: dict) -> dict:
        members = {name: value for name, value in raw.items() if not name.startswith("__")}
        return self.checks(decode_sample(members, raw["__key__"]), raw.get("__url__", "?"))


class ShardDataset(IterableDataset):
    """Windows of every clip of the shards, for torch's DataLoader, read with the `webdataset` library.

    Each epoch the shard list is shuffled identically on every node (seed, epoch), then split by
    node (torch.distributed rank or RANK/WORLD_SIZE) and by DataLoader worker, so each shard is read
    by exactly one worker of one node per epoch: give a dataset at least nodes x workers shards.
    Decoded clips pass a shuffle buffer, are cut into windows, and the windows pass a second buffer
    (a clip's windows arrive together). Call set_epoch(e) before each epoch to reshuffle (with
    DataLoader(persistent_workers=True) the workers keep the epoch they started with).

    Each item is a dict of tensors as vtfset.dataset.reader.windows describes ("__key__" a str).
    """

    def __init__(self, paths: str | Path | Iterable[str | Path], split: str | None = None,
                 config: ReaderConfig = ReaderConfig()):
        super().__init__()
        self.shards = [str(p) for p in resolve_shards(paths, split)]
        self.config = config
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _shard_list(self) -> list[dict]:
        shards = list(self.shards)
        if self.config.shuffle_shards:
            random.Random(f"{self.config.seed}:{self.epoch}").shuffle(shards)
        return [{"url": url} for url in shards]

    def __iter__(self) -> Iterator[dict]:
        rank, world, worker, workers = wds.utils.pytorch_worker_info()
        if len(self.shards) < world:
            # A node with no shard would wait forever for its peers at the first collective.
            raise ValueError(f"{len(self.shards)} shard(s) for {world} nodes: write smaller shards "
                             "(ShardConfig.target_bytes) or use fewer nodes")
        # One stream of random numbers per (seed, epoch, node, worker): reproducible, and different
        # across workers so that their buffers do not shuffle in step.
        stream = f"{self.config.seed}:{self.epoch}:{rank}/{world}:{worker}/{workers}"
        stages = [functools.partial(iter, self._shard_list()), wds.split_by_node, wds.split_by_worker,
                  wds.tarfile_to_samples(), wds.map(_Decoded())]
        if self.config.shuffle_samples > 0:
            stages.append(wds.shuffle(self.config.shuffle_samples, initial=self.config.shuffle_samples,
                                      rng=random.Random(f"samples:{stream}")))
        stages.append(_Windows(self.config.windows))
        if self.config.shuffle_windows > 0:
            stages.append(wds.shuffle(self.config.shuffle_windows, initial=self.config.shuffle_windows,
                                      rng=random.Random(f"windows:{stream}")))
        return iter(wds.DataPipeline(*stages))
