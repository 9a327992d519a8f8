"""Reading shards: a plain-`tarfile` sample reader, and the trainer's torch IterableDataset of
fixed-length, time-aligned windows built on the `webdataset` library.

Both read a dataset (a folder with index.json) through the index, and only what it vouches for
(`verified_shards`): a readable format_version, subject-disjoint splits, only the shards it lists,
each inside its split's folder and with its listed sha256 (hashed before the first sample is
read), no unlisted .tar beside them (a test shard copied into train/ is how a test set leaks).
Every sample, from a dataset or a bare .tar, must have a safe key, appear once, and not be
rejected in QA. A refusal is a `DatasetRefused` naming the file or sample.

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

import hashlib
from collections.abc import Collection, Iterable, Iterator
from pathlib import Path

import numpy as np

from .config import WindowConfig
from .format import SampleError, check_key, decode_sample
from .schema import READABLE_VERSIONS, SAMPLE, SampleSpec
from .shards import INDEX, TarMemberError, iter_tar_samples, read_index, shard_file

HASH_CHUNK = 1 << 20


class DatasetRefused(ValueError):
    """A dataset or sample the readers will not read; the message names the file or sample and why."""


def verified_shards(root: str | Path, split: str | None = None) -> list[Path]:
    """The shards of a dataset (or of one split) in index order, each checked before any is read
    (see the module's docstring)."""
    root = Path(root)
    try:
        index = read_index(root)
    except (OSError, ValueError) as e:
        raise DatasetRefused(str(e)) from None
    where = root / INDEX
    if index.get("format_version") not in READABLE_VERSIONS:
        raise DatasetRefused(f"{where}: format_version {index.get('format_version')!r}, expected one of "
                             f"{READABLE_VERSIONS}")
    owner: dict[str, str] = {}
    for name, entry in sorted(index.get("splits", {}).items()):
        for subject in entry.get("subject_ids", []) if isinstance(entry.get("subject_ids"), list) else []:
            if owner.setdefault(str(subject), name) != name:
                raise DatasetRefused(f"{where}: subject {subject!r} is in both {owner[str(subject)]} and {name}; "
                                     "the splits must be subject-disjoint (`vtfset shards validate` lists it)")
    out: list[Path] = []
    for entry in index.get("shards", []):
        if split is not None and not (isinstance(entry, dict) and entry.get("split") == split):
            continue
        try:
            path = shard_file(root, entry)
        except ValueError as e:
            raise DatasetRefused(str(e)) from None
        folder = root / entry["split"]
        if path.resolve().parent != folder.resolve():
            raise DatasetRefused(f"{where}: shard path {entry['path']!r} is not in the dataset's {entry['split']}/ folder")
        digest = _sha256(path, where)
        if digest != entry.get("sha256"):
            raise DatasetRefused(f"{path}: sha256 {digest[:12]}..., but {where} lists {str(entry.get('sha256'))[:12]}...; "
                                 "the shard changed after the dataset was written (`vtfset shards validate`)")
        out.append(path)
    if split is not None and not out:
        raise DatasetRefused(f"{where}: no shards of split {split!r} (splits: {sorted(index.get('splits', {}))})")
    listed = {p.resolve() for p in out}
    for folder in sorted({p.parent for p in out}):
        extra = sorted(p for p in folder.glob("*.tar") if p.resolve() not in listed)
        if extra:
            raise DatasetRefused(f"{extra[0]}: in {folder} but not in {where}; a shard the index does not list is "
                                 "never read (`vtfset shards validate` names every such file)")
    return out


def _sha256(path: Path, where: Path) -> str:
    digest = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            while chunk := f.read(HASH_CHUNK):
                digest.update(chunk)
    except OSError as e:
        raise DatasetRefused(f"{path}: listed in {where} but cannot be read ({e.strerror or e})") from None
    return digest.hexdigest()


class SampleChecks:
    """The checks every sample read passes, whatever its shard: a key that cannot name a path
    outside the dataset, each key once in the stream, and no clip rejected in QA."""

    def __init__(self) -> None:
        self.seen: set[str] = set()

    def __call__(self, sample: dict, where: str | Path) -> dict:
        key = sample.get("__key__")
        try:
            check_key(key)
        except SampleError as e:
            raise DatasetRefused(f"{where}: {e}") from None
        if key in self.seen:
            raise DatasetRefused(f"{where}: sample {key} a second time; each clip is in a dataset once "
                                 "(`vtfset shards validate` names both)")
        self.seen.add(key)
        meta = sample.get("json")
        qa = meta.get("qa") if isinstance(meta, dict) else None
        if isinstance(qa, dict) and qa.get("verdict") == "rejected":
            raise DatasetRefused(f"{where}: sample {key} was rejected in QA, yet it is in the shards; rebuild "
                                 "the dataset (`vtfset run`) so the shard stage leaves it out")
        return sample


def resolve_shards(paths: str | Path | Iterable[str | Path], split: str | None = None) -> list[Path]:
    """Shard files from a dataset root (its index, optionally one split), a folder of shards, a
    single .tar, or a list of any of these."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    out: list[Path] = []
    for path in map(Path, paths):
        if path.is_dir() and (path / INDEX).is_file():
            out += verified_shards(path, split)
        elif path.is_dir() and (path.parent / INDEX).is_file():  # a dataset's split folder: its index still rules
            out += verified_shards(path.parent, path.name)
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


def iter_samples(paths: str | Path | Iterable[str | Path], split: str | None = None,
                 arrays: Collection[str] | None = None, spec: SampleSpec = SAMPLE) -> Iterator[dict]:
    """Every sample of the shards, in order, as {"__key__", "json", "npz", "audio", "sample_rate"}
    (and "mp4" bytes when the sample has one: `format.decode_sample`), reading each tar as a stream;
    a dataset through its index (`verified_shards`), every sample through `SampleChecks`. `arrays`:
    the npz arrays to read (default all of them)."""
    checks = SampleChecks()
    for path in resolve_shards(paths, split):
        with open(path, "rb") as file:
            try:
                for key, members in iter_tar_samples(file):
                    yield checks(decode_sample(members, key, arrays, spec), path)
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
