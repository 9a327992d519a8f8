"""WebDataset tar shards, byte-reproducible and written atomically, and their index.json.

A shard is a POSIX pax tar (ustar headers; a pax extended header only for a member name over 100
bytes) of regular files `<key>.<extension>`, a sample's members adjacent and in extension order,
each with mtime 0, uid/gid 0, empty user and group names and mode 0644, as webdataset's TarWriter
writes them with the options below. The same samples in the same order therefore give the same
bytes. A shard is written under a temporary name in its folder, fsynced and renamed, so a killed
writer leaves at most a hidden `.<name>.*.tmp`, never a partial file under a shard's name.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tarfile
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from vtfset import __version__
from vtfset.atomic import atomic_write_bytes, fsync_dir

from ..lazy import lazy_module
from .config import ShardConfig
from .format import SampleError, check_key
from .schema import FORMAT_NAME, FORMAT_VERSION, SAMPLE, SampleSpec

wds = lazy_module("webdataset")  # it imports torch (1.6 s): loaded by the first shard written, not with vtfset

INDEX = "index.json"
# The review's verdicts, which the QA gate reads; a shipped sample's are only accepted or unreviewed.
QA_VERDICTS = ("accepted", "rejected", "unreviewed")
_BLOCK = tarfile.BLOCKSIZE


@dataclass
class ShardInfo:
    """One finished shard: `path` relative to the dataset root (e.g. "train/train-000000.tar")."""
    path: str
    split: str
    samples: int
    bytes: int
    sha256: str
    subjects: list[str] = field(default_factory=list)
    seconds: float = 0.0
    frames: int = 0

    @property
    def name(self) -> str:
        return Path(self.path).name

    def entry(self) -> dict:
        return {"path": self.path, "split": self.split, "samples": self.samples, "bytes": self.bytes,
                "sha256": self.sha256}


def shard_name(split: str, index: int) -> str:
    return f"{split}-{index:06d}.tar"


def shard_order(keys: Iterable[str], seed: int = 0) -> list[str]:
    """The keys in the order the shard stage lays them out: by sha256 of (seed, key), so that
    consecutive clips (one subject's, one video's) spread over the shards, and the order depends
    on nothing but the keys and the seed."""
    return sorted(keys, key=lambda k: hashlib.sha256(f"{seed}:{k}".encode()).hexdigest())


def member_bytes(size: int) -> int:
    """The bytes one member of `size` bytes takes in a shard with a short (ustar) name."""
    return _BLOCK + -(-size // _BLOCK) * _BLOCK


class _HashingWriter:
    """The file a shard is written to: counts and hashes every byte on its way to disk."""

    def __init__(self, file: BinaryIO):
        self.file, self.sha256, self.size = file, hashlib.sha256(), 0

    def write(self, data) -> int:
        self.sha256.update(data)
        self.size += len(data)
        return self.file.write(data)


def tar_writer(file: BinaryIO):
    """webdataset's TarWriter set to write vtfset's bytes (docs/data-format.md, section 2): members
    as given (no encoding), owner and group empty (uid and gid are tarfile's 0), mode 0644, mtime 0.
    webdataset 1.0 passes no format on to tarfile, whose default is pax; it is named here so that
    a webdataset that does pass it on still writes pax."""
    return wds.TarWriter(file, user="", group="", mode=0o644, mtime=0, encoder=False, format="PAX_FORMAT")


class ShardWriter:
    """Writes one split's samples into `<directory>/<split>-000000.tar`, `-000001.tar`, ...

        with ShardWriter(root / "train", "train", config) as writer:
            for key in shard_order(keys, config.order_seed):
                writer.write(key, build_sample(...))
        infos = writer.shards

    A sample never straddles shards. On an exception inside the `with`, the shard being written is
    deleted and the shards already finished stay (each is complete). `paths_relative_to` is the
    dataset root that ShardInfo.path is relative to (default: the directory's parent).
    """

    def __init__(self, directory: str | Path, split: str, config: ShardConfig = ShardConfig(),
                 paths_relative_to: str | Path | None = None, spec: SampleSpec = SAMPLE):
        check_key(split)
        self.directory, self.split, self.config, self.spec = Path(directory), split, config, spec
        self.root = Path(paths_relative_to) if paths_relative_to is not None else self.directory.parent
        self.directory.mkdir(parents=True, exist_ok=True)
        # Left by a killed writer of this split: never a shard, so safe to drop.
        for stale in self.directory.glob(f".{split}-*.tmp"):
            stale.unlink()
        self.shards: list[ShardInfo] = []
        self._keys: set[str] = set()
        self._tar = None
        self._file: BinaryIO | None = None
        self._hashing: _HashingWriter | None = None
        self._temporary: Path | None = None
        self._current: ShardInfo | None = None

    def __enter__(self) -> "ShardWriter":
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if kind is None:
            self.close()
        else:
            self.abort()

    def write(self, key: str, members: dict[str, bytes]) -> None:
        check_key(key)
        if key in self._keys:
            raise SampleError(f"{self.split}: sample key {key!r} written twice")
        unknown = sorted(set(members) - set(self.spec.extensions))
        if unknown:
            raise SampleError(f"{key}: unknown member extension(s) {unknown}, expected some of "
                              f"{self.spec.extensions}")
        try:
            meta = json.loads(members["json"])
        except KeyError:
            raise SampleError(f"{key}: a sample needs its .json member") from None
        except ValueError as e:
            raise SampleError(f"{key}: its .json does not parse ({e})") from None
        size = sum(member_bytes(len(data)) for data in members.values())
        current = self._current
        if current is not None and current.samples and (
                current.bytes + size > self.config.target_bytes
                or (self.config.max_samples and current.samples >= self.config.max_samples)):
            self._finish()
        if self._current is None:
            self._start()
        self._tar.write({"__key__": key, **members})  # members in extension order
        self._keys.add(key)
        shard = self._current
        shard.samples += 1
        shard.bytes = self._tar.tarstream.offset  # the file lags: tarfile's stream buffers a record
        shard.frames += int(meta.get("frames", 0))
        fps = float(meta.get("fps") or 0)
        shard.seconds += int(meta.get("frames", 0)) / fps if fps > 0 else 0.0
        if meta.get("subject") is not None and meta["subject"] not in shard.subjects:
            shard.subjects.append(meta["subject"])

    def close(self) -> list[ShardInfo]:
        if self._current is not None:
            self._finish()
        return self.shards

    def abort(self) -> None:
        """Drop the shard being written (its temporary file); finished shards stay."""
        if self._tar is not None:
            # Closed before its file, or tarfile flushes its buffer into the closed file when collected;
            # what it writes is deleted below, and an error in it would hide the one that aborted.
            with contextlib.suppress(OSError, ValueError):
                self._tar.close()
            self._file.close()
        if self._temporary is not None and self._temporary.exists():
            self._temporary.unlink()
        self._tar = self._file = self._hashing = self._temporary = self._current = None

    def _start(self) -> None:
        name = shard_name(self.split, len(self.shards))
        self._temporary = self.directory / f".{name}.{uuid.uuid4().hex[:8]}.tmp"
        self._file = open(self._temporary, "wb")
        self._hashing = _HashingWriter(self._file)
        self._tar = tar_writer(self._hashing)
        path = (self.directory / name).resolve().relative_to(self.root.resolve()).as_posix()
        self._current = ShardInfo(path=path, split=self.split, samples=0, bytes=0, sha256="")

    def _finish(self) -> None:
        self._tar.close()  # writes the end-of-archive blocks and pads to a whole record
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        shard = self._current
        shard.bytes, shard.sha256 = self._hashing.size, self._hashing.sha256.hexdigest()
        shard.subjects.sort()
        os.replace(self._temporary, self.directory / Path(shard.path).name)
        fsync_dir(self.directory)
        self.shards.append(shard)
        self._tar = self._file = self._hashing = self._temporary = self._current = None


def admit_clips(verdicts: Mapping[str, str], include_unreviewed: bool = True) -> tuple[list[str], dict[str, int]]:
    """The clips that may enter shards, from their QA verdicts {clip: accepted|rejected|unreviewed}
    (the last decision per clip), and the counts: {"accepted", "unreviewed", "rejected",
    "unreviewed_left_out"}. Rejected clips never enter."""
    counts = {"accepted": 0, "unreviewed": 0, "rejected": 0, "unreviewed_left_out": 0}
    admitted = []
    for clip, verdict in sorted(verdicts.items()):
        if verdict not in QA_VERDICTS:
            raise SampleError(f"clip {clip!r}: QA verdict {verdict!r}, expected one of {QA_VERDICTS}")
        counts[verdict] += 1
        if verdict == "accepted" or (verdict == "unreviewed" and include_unreviewed):
            admitted.append(clip)
        elif verdict == "unreviewed":
            counts["unreviewed_left_out"] += 1
    return admitted, counts


def write_split(root: str | Path, split: str, keys: Iterable[str], members_of: Callable[[str], dict[str, bytes]],
                config: ShardConfig = ShardConfig()) -> list[ShardInfo]:
    """Write one split's shards under root/split: the keys in shard_order, each sample's members
    built by members_of(key) only when it is written (one sample in memory at a time)."""
    root = Path(root)
    with ShardWriter(root / split, split, config, paths_relative_to=root) as writer:
        for key in shard_order(keys, config.order_seed):
            writer.write(key, members_of(key))
    return writer.shards


# --- index -----------------------------------------------------------------------------------------

def split_summaries(shards: Iterable[ShardInfo]) -> dict[str, dict]:
    """Per split: shards, samples, subjects (count and ids), frames and hours, from the shard infos."""
    out: dict[str, dict] = {}
    for shard in shards:
        entry = out.setdefault(shard.split, {"shards": 0, "samples": 0, "frames": 0, "seconds": 0.0,
                                             "subject_ids": set()})
        entry["shards"] += 1
        entry["samples"] += shard.samples
        entry["frames"] += shard.frames
        entry["seconds"] += shard.seconds
        entry["subject_ids"].update(shard.subjects)
    for entry in out.values():
        entry["subject_ids"] = sorted(entry["subject_ids"])
        entry["subjects"] = len(entry["subject_ids"])
        entry["hours"] = round(entry.pop("seconds") / 3600, 6)
    return dict(sorted(out.items()))


def write_index(root: str | Path, shards: Iterable[ShardInfo], stats: dict | None = None,
                fingerprint: str = "") -> Path:
    """Write `<root>/index.json` atomically: every shard (path, split, samples, bytes, sha256), the
    per-split summaries, the dataset fingerprint and any further statistics the caller adds (e.g.
    the shard stage's QA counts). Nothing in it depends on when it was written."""
    shards = sorted(shards, key=lambda s: s.path)
    index = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "vtfset_version": __version__,
        "fingerprint": fingerprint,
        "shards": [shard.entry() for shard in shards],
        "splits": split_summaries(shards),
        "stats": stats or {},
    }
    path = Path(root) / INDEX
    atomic_write_bytes(path, (json.dumps(index, indent=2, sort_keys=True) + "\n").encode())
    return path


def read_index(root: str | Path) -> dict:
    path = Path(root) / INDEX
    try:
        index = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no index (expected a dataset written by the shard stage)") from None
    except ValueError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(index, dict):
        raise ValueError(f"{path}: a JSON {type(index).__name__}, expected the index object")
    if index.get("format") != FORMAT_NAME:
        raise ValueError(f"{path}: format {index.get('format')!r}, expected {FORMAT_NAME!r}")
    splits = index.get("splits", {})
    if not isinstance(index.get("shards", []), list) or not isinstance(splits, dict) \
            or not all(isinstance(summary, dict) for summary in splits.values()):
        raise ValueError(f"{path}: expected 'shards' a list and 'splits' an object of per-split objects")
    return index


def shard_file(root: str | Path, entry: object) -> Path:
    """The file of one index shard entry: its path relative to the dataset root and inside it
    (after resolving links); ValueError for an entry without a path and split, an absolute path,
    or one that leaves the dataset (`../`, a link to elsewhere)."""
    root = Path(root)
    if not (isinstance(entry, dict) and isinstance(entry.get("path"), str) and isinstance(entry.get("split"), str)):
        raise ValueError(f"{root / INDEX}: shard entry {entry!r}: expected path, split, samples, bytes, sha256")
    relative = entry["path"]
    path = root / relative
    if Path(relative).is_absolute() or not path.resolve().is_relative_to(root.resolve()):
        raise ValueError(f"{root / INDEX}: shard path {relative!r} is outside the dataset folder {root}")
    return path


def shard_paths(root: str | Path, split: str | None = None) -> list[Path]:
    """The shards of a dataset (or of one split) in index order."""
    root = Path(root)
    index = read_index(root)
    paths = [shard_file(root, s) for s in index.get("shards", []) if split is None or (isinstance(s, dict)
                                                                                         and s.get("split") == split)]
    if split is not None and not paths:
        raise ValueError(f"{root / INDEX}: no shards of split {split!r} (splits: {sorted(index.get('splits', {}))})")
    return paths


# --- reading members -------------------------------------------------------------------------------

class TarMemberError(ValueError):
    """A member that breaks the shard layout: not a regular file, a bad name, a repeated key."""


def iter_members(file: BinaryIO) -> Iterator[tarfile.TarInfo | tuple[tarfile.TarInfo, bytes]]:
    """(info, data) for each regular member of a tar read as a stream (one member in memory at a
    time); other entries (directories, links) are yielded as their bare TarInfo."""
    try:
        with tarfile.open(fileobj=file, mode="r|") as tar:
            for info in tar:
                if not info.isreg():
                    yield info
                    continue
                yield info, tar.extractfile(info).read()
    except (tarfile.TarError, EOFError) as e:  # truncated, empty or not a tar at all
        raise TarMemberError(f"not a readable tar ({e})") from None


def split_name(name: str) -> tuple[str, str]:
    """(key, extension) of a member name, as WebDataset splits it: at the first dot of the basename."""
    directory, _, base = name.rpartition("/")
    stem, dot, extension = base.partition(".")
    if not dot or not stem:
        raise TarMemberError(f"member {name!r}: expected <key>.<extension>")
    return (f"{directory}/{stem}" if directory else stem), extension


def iter_tar_samples(file: BinaryIO) -> Iterator[tuple[str, dict[str, bytes]]]:
    """(key, {extension: bytes}) per sample of a shard stream, grouping adjacent members by key as
    WebDataset does. Raises TarMemberError on a member that is not a regular `<key>.<ext>` file or
    that repeats an extension of its sample."""
    key, members = None, {}
    for entry in iter_members(file):
        if isinstance(entry, tarfile.TarInfo):
            raise TarMemberError(f"member {entry.name!r}: expected a regular file")
        info, data = entry
        member_key, extension = split_name(info.name)
        if member_key != key:
            if key is not None:
                yield key, members
            key, members = member_key, {}
        if extension in members:
            raise TarMemberError(f"member {info.name!r}: sample {key!r} has a second .{extension}")
        members[extension] = data
    if key is not None:
        yield key, members
