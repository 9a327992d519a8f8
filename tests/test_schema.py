"""vtfset.dataset.schema: one SampleSpec from which the writer, validate and the readers derive what a
sample holds. A new member is a line of the spec: these tests add one to a copy of the spec and
change no other code."""

from __future__ import annotations

import dataclasses
import hashlib
import io
import re
import tarfile
from pathlib import Path

import numpy as np
import pytest

from vtfset.dataset.format import SampleError, build_sample
from vtfset.dataset.reader import iter_samples
from vtfset.dataset.schema import FRAMES, SAMPLE, SAMPLE_RATE, Array, Member, SampleSpec
from vtfset.dataset.shards import ShardWriter, write_index
from vtfset.dataset.validate import validate

FPS = 30.0


def _sample(key: str, frames: int = 12, spec: SampleSpec = SAMPLE, drop: str = "",
            **arrays: np.ndarray) -> dict[str, bytes]:
    """A sample of every array the spec names (random; but `drop`; `arrays` replace theirs), and
    silent audio."""
    rng = np.random.default_rng(len(key))
    made = {a.name: rng.normal(size=a.shape_of(frames)).astype(a.dtype) for a in spec.arrays
            if a.name not in ("time", drop)}
    meta = {"key": key, "video_id": key[:-4], "clip_id": key, "subject": f"subject-{key}", "split": "train",
            "start_s": 0.0, "end_s": frames / FPS, "source": f"{key}.mp4", "pack": {"name": "test"},
            "fingerprints": {}, "qa": {"verdict": "accepted", "flags": []}, "coefficients": "smoothed"}
    audio = np.zeros(round(frames * SAMPLE_RATE / FPS), np.float32), SAMPLE_RATE
    return build_sample(meta, audio, {**made, **arrays}, spec=spec)


def _dataset(root: Path, samples: dict[str, dict[str, bytes]], spec: SampleSpec = SAMPLE) -> Path:
    with ShardWriter(root / "train", "train", spec=spec) as writer:
        for key, members in samples.items():
            writer.write(key, members)
    write_index(root, writer.shards)
    return root


def test_a_new_array_in_the_spec_is_built_validated_and_read(tmp_path):
    spec = dataclasses.replace(SAMPLE, arrays=SAMPLE.arrays + (Array("blink", (FRAMES, 2)),))
    root = _dataset(tmp_path / "new", {"a-000": _sample("a-000", spec=spec)}, spec)
    assert validate(root, spec) == []
    (sample,) = iter_samples(root, spec=spec)
    assert sample["npz"]["blink"].shape == (12, 2) and sample["npz"]["blink"].dtype == np.float32
    # Today's spec knows no such array.
    assert any("arrays the format does not define: ['blink']" in p.message for p in validate(root))

    with pytest.raises(SampleError, match="array blink is missing"):
        _sample("b-000", spec=spec, drop="blink")
    with pytest.raises(SampleError, match=re.escape("blink has shape (12, 3), expected (12, 2)")):
        _sample("b-000", spec=spec, blink=np.zeros((12, 3)))
    old = _dataset(tmp_path / "old", {"b-000": _sample("b-000")})  # written without it
    assert [(p.kind, p.message) for p in validate(old, spec)] == [("array", "npz lacks blink (float32 (12, 2))")]


def test_a_new_tar_member_in_the_spec_is_written_validated_and_read(tmp_path):
    spec = dataclasses.replace(SAMPLE, members=SAMPLE.members + (Member("transcript", ("txt",)),))
    root = _dataset(tmp_path / "new", {"a-000": {**_sample("a-000"), "txt": b"hello"}}, spec)
    assert validate(root, spec) == []
    (sample,) = iter_samples(root, spec=spec)
    assert sample["transcript"] == b"hello"
    assert any("unknown member extension(s) ['txt']" in p.message for p in validate(root))
    with pytest.raises(SampleError, match=r"unknown member extension\(s\) \['txt'\]"):
        with ShardWriter(tmp_path / "refused" / "train", "train") as writer:
            writer.write("a-000", {**_sample("a-000"), "txt": b"hello"})

    old = _dataset(tmp_path / "old", {"b-000": _sample("b-000")})
    assert [(p.kind, p.message) for p in validate(old, spec)] == [("schema", "no .txt member")]
    with pytest.raises(SampleError, match=r"b-000: no \.txt member"):
        list(iter_samples(old, spec=spec))


def test_the_json_fields_are_checked_by_their_kind_and_choices():
    problems = dict(SAMPLE.field_problems({"fps": 0, "subject": ["s1"], "qa": {"verdict": "rejected"},
                                           "coefficients": "smoothed", "sync": None}))
    assert problems["fps"] == "fps 0, expected a positive number"
    assert problems["subject"] == "subject ['s1'], expected text"
    assert problems["qa.verdict"] == "qa.verdict 'rejected', expected one of ('accepted', 'unreviewed')"
    assert problems["key"] == "json lacks key"
    assert problems["sync"] == "sync None, expected an object"
    assert "coefficients" not in problems and "motion" not in problems  # right, and optional
    assert dict(SAMPLE.field_problems({"qa": 5}))["qa"] == "qa 5, expected an object"  # and not its verdict


def _reference_tar(samples: dict[str, dict[str, bytes]]) -> bytes:
    """A shard as docs/data-format.md section 2 describes it, written with tarfile alone."""
    out = io.BytesIO()
    with tarfile.open(fileobj=out, mode="w", format=tarfile.PAX_FORMAT) as tar:
        for key, members in samples.items():
            for extension in sorted(members):
                info = tarfile.TarInfo(f"{key}.{extension}")
                info.size, info.mtime, info.mode, info.uid, info.gid, info.uname, info.gname = \
                    len(members[extension]), 0, 0o644, 0, 0, "", ""
                tar.addfile(info, io.BytesIO(members[extension]))
    return out.getvalue()


def test_the_shard_writer_writes_the_bytes_the_format_describes(tmp_path):
    """ShardWriter writes through webdataset's TarWriter; its bytes are the format's, a pax header
    for a name over 100 bytes included."""
    samples = {key: _sample(key) for key in ("v" * 150 + "-000", "short-000")}
    _dataset(tmp_path, samples)
    shard = (tmp_path / "train" / "train-000000.tar").read_bytes()
    assert shard == _reference_tar(samples)
    assert b"PaxHeader" in shard and len(shard) % tarfile.RECORDSIZE == 0
    index = (tmp_path / "index.json").read_text()
    assert hashlib.sha256(shard).hexdigest() in index


def test_the_docs_list_every_array_of_the_spec():
    doc = (Path(__file__).parent.parent / "docs" / "data-format.md").read_text()
    for array in SAMPLE.arrays:
        shape = " x ".join("N" if d == FRAMES else str(d) for d in array.shape)
        if array.name.startswith("raw_"):
            assert "| `raw_shape` ... `raw_detail` | as above |" in doc
        else:
            assert re.search(rf"\| `{array.name}` \| {re.escape(shape)}\b", doc), f"docs/data-format.md: {array.name}"
