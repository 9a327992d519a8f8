"""`vtfset shards validate DIR`: every check a consumer relies on, streaming one sample at a time.

Each shard is read once, as a stream, through a hash: its sha256 and size are compared with the
index while its samples are checked, so memory holds one sample (plus a key and a subject per clip
for the duplicate and leakage checks), whatever the dataset's size. Every problem names its shard
and, where there is one, its key.
"""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from ..lazy import lazy_module
from ..manifest import SPLITS, is_clip_id
from .format import SampleError, check_key, decode_audio, decode_npz, expected_audio_samples
from .schema import DECLARED, FORMAT_VERSION, READABLE_VERSIONS, SAMPLE, SAMPLE_RATE, SampleSpec
from .shards import INDEX, TarMemberError, iter_tar_samples, read_index, shard_file

av = lazy_module("av")

TRAIN = SPLITS[0]  # the split a trainer reads
AUDIO_TOLERANCE = 1  # samples: frames vs audio may differ by this rounding (docs/data-format.md)
_TIME_TOLERANCE = 1e-9  # seconds


@dataclass(frozen=True)
class Problem:
    shard: str  # relative to the dataset root; "index.json" for the index itself
    key: str | None
    kind: str  # index, split, checksum, size, tar, member, schema, array, nonfinite, audio, alignment, duplicate, leak
    message: str

    def __str__(self) -> str:
        where = f"{self.shard}:{self.key}" if self.key else self.shard
        return f"{where}: {self.kind}: {self.message}"


class _HashingReader:
    def __init__(self, file: BinaryIO):
        self.file, self.sha256, self.size = file, hashlib.sha256(), 0

    def read(self, n: int = -1) -> bytes:
        data = self.file.read(n)
        self.sha256.update(data)
        self.size += len(data)
        return data

    def drain(self) -> None:
        while self.read(1 << 20):
            pass


def validate(root: str | Path, spec: SampleSpec = SAMPLE) -> list[Problem]:
    return list(iter_problems(root, spec))


def iter_problems(root: str | Path, spec: SampleSpec = SAMPLE) -> Iterator[Problem]:
    root = Path(root)
    try:
        index = read_index(root)
    except (OSError, ValueError) as e:
        yield Problem(INDEX, None, "index", str(e))
        return
    if index.get("format_version") not in READABLE_VERSIONS:
        yield Problem(INDEX, None, "index", f"format_version {index.get('format_version')!r}, "
                                            f"expected one of {READABLE_VERSIONS}")
    version = index.get("format_version") if isinstance(index.get("format_version"), int) else FORMAT_VERSION
    listed = {entry["path"] for entry in index.get("shards", [])
              if isinstance(entry, dict) and isinstance(entry.get("path"), str)}
    on_disk = {p.relative_to(root).as_posix() for p in root.glob("*/*.tar")}
    for path in sorted(on_disk - listed):
        yield Problem(path, None, "index", "shard on disk but not in the index")
    keys: dict[str, str] = {}  # key -> shard it was first seen in
    subject_splits: dict[str, dict[str, str]] = {}  # subject -> {split: first key seen there}
    counts: dict[str, dict] = {}
    for entry in index.get("shards", []):
        if not (isinstance(entry, dict) and isinstance(entry.get("path"), str) and isinstance(entry.get("split"), str)):
            yield Problem(INDEX, None, "index", f"shard entry {entry!r}: expected path, split, samples, bytes, sha256")
            continue
        shard, split = entry["path"], entry["split"]
        try:
            path = shard_file(root, entry)
        except ValueError:  # absolute, `../` or a link out: never opened
            yield Problem(shard, None, "index", "the path leaves the dataset folder (absolute, '..' or a link "
                                                "to elsewhere); shards must lie inside it")
            continue
        if Path(shard).parent.as_posix() != split:  # exactly <split>/<name>.tar, as the readers require
            yield Problem(shard, None, "index", f"listed under split {split!r} but lies in folder "
                                                f"{Path(shard).parent.as_posix()!r}")
        if not path.is_file():
            yield Problem(shard, None, "index", "listed in the index but missing")
            continue
        tally = counts.setdefault(split, {"samples": 0, "subjects": set()})
        samples = 0
        with open(path, "rb") as file:
            reader = _HashingReader(file)
            try:
                for key, members in iter_tar_samples(reader):
                    samples += 1
                    if key in keys:
                        yield Problem(shard, key, "duplicate", f"key also in {keys[key]}")
                    else:
                        keys[key] = shard
                    yield from check_sample(shard, split, key, members, spec)
                    meta = _meta(members)
                    if version >= 3 and meta is not None and isinstance(meta.get("video_id"), str) \
                            and not is_clip_id(key, meta["video_id"]):
                        yield Problem(shard, key, "schema", f"key {key!r}: expected the clip's id, "
                                                            f"{meta['video_id']}-<clip number, 3 digits> "
                                                            "(format version 3)")
                    if meta is not None and isinstance(meta.get("subject"), str):
                        subject = meta["subject"]
                        tally["subjects"].add(subject)
                        subject_splits.setdefault(subject, {}).setdefault(split, key)
            except (tarfile.TarError, TarMemberError, EOFError) as e:
                yield Problem(shard, None, "tar", f"unreadable after {samples} sample(s): {e}")
            reader.drain()
        tally["samples"] += samples
        if reader.size != entry.get("bytes"):
            yield Problem(shard, None, "size", f"{reader.size} bytes, the index says {entry.get('bytes')}")
        if reader.sha256.hexdigest() != entry.get("sha256"):
            yield Problem(shard, None, "checksum", f"sha256 {reader.sha256.hexdigest()}, the index says "
                                                   f"{entry.get('sha256')}")
        if samples != entry.get("samples"):
            yield Problem(shard, None, "index", f"{samples} sample(s), the index says {entry.get('samples')}")
    for subject, splits in sorted(subject_splits.items()):
        if len(splits) > 1:
            where = ", ".join(f"{split} (e.g. {key})" for split, key in sorted(splits.items()))
            yield Problem(INDEX, None, "leak", f"subject {subject!r} is in {len(splits)} splits: {where}")
    splits = index.get("splits", {})
    if TRAIN not in splits:
        yield Problem(INDEX, None, "split", f"no {TRAIN!r} split (the index lists {', '.join(map(repr, splits)) or 'none'}): "
                                            "a trainer finds nothing to train on")
    for split, summary in sorted(splits.items()):
        if not counts.get(split, {}).get("samples"):
            yield Problem(INDEX, None, "split", f"split {split!r} holds no samples")
    for split, summary in sorted(index.get("splits", {}).items()):
        found = counts.get(split, {"samples": 0, "subjects": set()})
        if summary.get("samples") != found["samples"]:
            yield Problem(INDEX, None, "index", f"split {split!r}: {found['samples']} sample(s) in its shards, "
                                                f"the index says {summary.get('samples')}")
        if summary.get("subjects") != len(found["subjects"]):
            yield Problem(INDEX, None, "index", f"split {split!r}: {len(found['subjects'])} subject(s) in its "
                                                f"shards, the index says {summary.get('subjects')}")


def _meta(members: dict[str, bytes]) -> dict | None:
    try:
        meta = json.loads(members["json"].decode("utf-8"))
    except (KeyError, UnicodeDecodeError, ValueError):
        return None
    return meta if isinstance(meta, dict) else None


def check_sample(shard: str, split: str, key: str, members: dict[str, bytes],
                 spec: SampleSpec = SAMPLE) -> Iterator[Problem]:
    """The problems of one sample of a shard of `split`."""
    def problem(kind: str, message: str) -> Problem:
        return Problem(shard, key, kind, message)

    try:
        check_key(key)
    except SampleError as e:
        yield problem("member", str(e))
    dotted = sorted(ext for ext in members if "." in ext)
    for ext in dotted:
        yield problem("member", f"member {key}.{ext}: a dot in its key (WebDataset reads key {key!r}, "
                                f"extension {ext!r}); keys have no dots")
    unknown = sorted(set(members) - set(spec.extensions) - set(dotted))
    if unknown:
        yield problem("member", f"unknown member extension(s) {unknown}, expected some of {spec.extensions}")
    for message in spec.member_problems(members):
        yield problem("schema", message)
    if "json" not in members:
        return
    try:
        meta = json.loads(members["json"].decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        yield problem("schema", f"json does not parse ({e})")
        return
    if not isinstance(meta, dict):
        yield problem("schema", "json is not an object")
        return
    wrong = set()
    for name, message in spec.field_problems(meta):
        wrong.add(name)
        yield problem("schema", message)
    if meta.get("key") != key:
        yield problem("schema", f"json key {meta.get('key')!r} differs from the member key")
    if meta.get("split") != split:
        yield problem("schema", f"json split {meta.get('split')!r} in a shard of split {split!r}")
    fps = meta["fps"] if "fps" not in wrong else None
    frames = meta["frames"] if "frames" not in wrong else None
    if fps is not None and frames is not None and "audio_samples" not in wrong:
        expected = expected_audio_samples(frames, fps, SAMPLE_RATE)
        if abs(meta["audio_samples"] - expected) > AUDIO_TOLERANCE:
            yield problem("alignment", f"audio_samples {meta['audio_samples']} for {frames} frames at {fps:g} fps, "
                                       f"expected {expected} (+-{AUDIO_TOLERANCE})")

    if "npz" in members:
        try:
            arrays = decode_npz(members["npz"])
        except (ValueError, OSError, zipfile.BadZipFile, EOFError) as e:
            yield problem("array", f"npz does not load ({e})")
        else:
            yield from (problem(kind, message) for kind, message in check_arrays(arrays, frames, fps, meta, spec))
    audio_members = [ext for ext in spec.member("audio").extensions if ext in members]
    if len(audio_members) == 1:
        extension = audio_members[0]
        try:
            audio, rate = decode_audio(members[extension], extension)
        except (SampleError, EOFError) as e:
            yield problem("audio", f".{extension} does not decode ({e})")
        else:
            if rate != SAMPLE_RATE:
                yield problem("audio", f".{extension} at {rate} Hz, expected {SAMPLE_RATE}")
            if len(audio) != meta.get("audio_samples"):
                yield problem("alignment", f".{extension} holds {len(audio)} samples, json audio_samples "
                                           f"{meta.get('audio_samples')!r}")
            if not np.all(np.isfinite(audio)):
                yield problem("nonfinite", f".{extension} has NaN or Inf samples")
    if "mp4" in members and frames is not None:
        yield from (problem("member", m) for m in _check_mp4(members["mp4"], frames))


def check_arrays(arrays: dict[str, np.ndarray], frames: int | None, fps: float | None, meta: dict,
                 spec: SampleSpec = SAMPLE) -> Iterator[tuple[str, str]]:
    """(kind, message) for each array that misses the spec or the json's own declarations (its
    "arrays"); `frames` and `fps` None where the json's are wrong."""
    n = frames if frames is not None else len(arrays.get("pose", ()))
    expected = [(array, array.required(meta.get("coefficients"))) for array in spec.arrays]
    declared = meta.get(DECLARED)
    for name, entry in (declared.items() if isinstance(declared, dict) else ()):
        try:
            expected.append((spec.declared(name, entry), True))
        except ValueError as e:
            yield "schema", str(e)
    for array, required in expected:
        shape = array.shape_of(n)
        if array.name not in arrays:
            if required:
                yield "array", f"npz lacks {array.name} ({array.dtype} {shape})"
            continue
        value = arrays[array.name]
        if value.shape != shape or value.dtype != np.dtype(array.dtype):
            yield "array", f"{array.name} is {value.dtype} {value.shape}, expected {array.dtype} {shape}"
            continue
        finite = np.isfinite(value.reshape(value.shape[0], -1)).all(axis=1) if value.size else np.ones(0, bool)
        if not finite.all():
            yield "nonfinite", f"{array.name} has NaN or Inf (first at row {int(np.flatnonzero(~finite)[0])})"
    extra = sorted(set(arrays) - {array.name for array, _ in expected})
    if extra:
        yield "array", f"npz has arrays the format does not define: {extra}"
    time = arrays.get("time")
    if fps is not None and time is not None and time.shape == (n,) and n:
        error = np.abs(time - np.arange(n) / fps).max()
        if error > _TIME_TOLERANCE:
            yield "array", f"time is off i / fps by up to {error:.3g} s (fps {fps:g})"


def _check_mp4(data: bytes, frames: int) -> Iterator[str]:
    try:
        with av.open(io.BytesIO(data)) as container:
            if not container.streams.video:
                yield "mp4 has no video stream"
                return
            stream = container.streams.video[0]
            if stream.frames and stream.frames != frames:
                yield f"mp4 has {stream.frames} frames, json frames {frames}"
    except av.error.FFmpegError as e:
        yield f"mp4 does not open ({e})"
