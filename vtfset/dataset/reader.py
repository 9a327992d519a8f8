"""Reading shards: a plain-`tarfile` sample reader, and the trainer's torch IterableDataset of
fixed-length, time-aligned windows built on the `webdataset` library.

    for sample in iter_samples("shards/", split="val"):     # needs neither torch nor webdataset
        sample["npz"]["pose"], sample["audio"], sample["json"]["subject"]

    loader = torch.utils.data.DataLoader(ShardDataset("shards/", "train"), batch_size=32, num_workers=2)

A window of W frames starting at frame f carries the frames f..f+W-1 of each chosen array and the
audio samples round(f * sr / fps) .. + round(W * sr / fps) - 1: the samples under those frames on
the grid of docs/data-format.md (frame i at i / fps, sample j at j / sr). Its audio length is the
same for every window, so windows batch; when W * sr / fps is not a whole number (not for 30 fps
and W a multiple of 3) the last sample may belong to the next frame.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from .config import WindowConfig
from .format import SampleError, decode_sample
from .shards import INDEX, TarMemberError, iter_tar_samples, shard_paths


def resolve_shards(paths: str | Path | Iterable[str | Path], split: str | None = None) -> list[Path]:
    """Shard files from a dataset root (its index, optionally one split), a folder of shards, a
    single .tar, or a list of any of these."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    out: list[Path] = []
    for path in map(Path, paths):
        if path.is_dir() and (path / INDEX).is_file():
            out += shard_paths(path, split)
        elif path.is_dir():
            found = sorted(path.glob("*.tar"))
            if not found:
                raise FileNotFoundError(f"{path}: no {INDEX} and no .tar shards")
            out += found
        elif path.is_file():
            out.append(path)
        else:
            raise FileNotFoundError(f"{path}: no such shard or dataset folder")
    return out


def iter_samples(paths: str | Path | Iterable[str | Path], split: str | None = None) -> Iterator[dict]:
    """Every sample of the shards, in order, as {"__key__", "json", "npz", "audio", "sample_rate"}
    (and "mp4" bytes when the sample has one), reading each tar as a stream."""
    for path in resolve_shards(paths, split):
        with open(path, "rb") as file:
            try:
                for key, members in iter_tar_samples(file):
                    yield decode_sample(members, key)
            except (TarMemberError, SampleError) as e:  # which file, as well as which member or sample
                raise type(e)(f"{path}: {e}") from None


def windows(sample: dict, config: WindowConfig = WindowConfig()) -> Iterator[dict]:
    """The fixed-length windows of one decoded sample, as numpy arrays:
    {"__key__", "start" (first frame), "frames" (real frames in it), "mask" bool W,
     "audio" float32 L, "audio_mask" bool L, and one float32 W x C array per name in config.arrays}.
    Frames and audio beyond the clip's end (only in a padded last window) are zeros, masked False."""
    if config.window <= 0 or config.stride <= 0:
        raise ValueError(f"window {config.window} and stride {config.stride} must be positive")
    meta, arrays, audio = sample["json"], sample["npz"], sample["audio"]
    fps, rate, key = float(meta["fps"]), int(sample["sample_rate"]), sample["__key__"]
    n = int(meta["frames"])
    missing = [name for name in config.arrays if name not in arrays]
    if missing:
        raise KeyError(f"{key}: the window arrays {missing} are not in the sample")
    width = config.window
    audio_length = round(width * rate / fps)
    starts = list(range(0, n - width + 1, config.stride))
    if config.pad_last and n > 0 and (not starts or starts[-1] + width < n):
        starts.append(starts[-1] + config.stride if starts else 0)
    for start in starts:
        real = min(width, n - start)
        window = {"__key__": key, "start": start, "frames": real, "mask": np.arange(width) < real}
        a0 = round(start * rate / fps)
        chunk = audio[a0:a0 + audio_length]
        window["audio"] = np.zeros(audio_length, np.float32)
        window["audio"][:len(chunk)] = chunk
        window["audio_mask"] = np.arange(audio_length) < len(chunk)
        for name in config.arrays:
            values = np.asarray(arrays[name], dtype=np.float32)
            out = np.zeros((width, *values.shape[1:]), np.float32)
            out[:real] = values[start:start + real]
            window[name] = out
        yield window


def __getattr__(name: str):
    # ShardDataset needs torch; importing it lazily keeps iter_samples usable without torch.
    if name == "ShardDataset":
        from .torch_reader import ShardDataset

        return ShardDataset
    raise AttributeError(name)
