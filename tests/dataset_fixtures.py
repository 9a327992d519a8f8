"""Small generated datasets for the dataset tests: random coefficient arrays, a tone-and-noise audio
track per clip written as the crop stage writes it (16-bit PCM mono WAV), shards and an index."""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vtfset.dataset.config import SampleConfig, ShardConfig
from vtfset.dataset.format import build_sample, expected_audio_samples
from vtfset.dataset.schema import COEFFICIENTS, RAW_PREFIX, SAMPLE_RATE
from vtfset.dataset.shards import ShardWriter, shard_order, write_index
from vtfset.media.audio import write_wav

FPS = 30.0


@dataclass(frozen=True)
class ClipSpec:
    key: str
    subject: str
    split: str
    frames: int


def clip_specs(subjects: int = 4, clips_per_subject: int = 2, frames: tuple[int, int] = (20, 40),
               seed: int = 0) -> list[ClipSpec]:
    rng = np.random.default_rng(seed)
    splits = ["train", "train", "val", "test"]
    specs = []
    for s in range(subjects):
        for c in range(clips_per_subject):
            specs.append(ClipSpec(f"sub{s:02d}-v{c:02d}-000", f"sub{s:02d}", splits[s % len(splits)],
                                  int(rng.integers(frames[0], frames[1] + 1))))
    return specs


def clip_arrays(spec: ClipSpec, seed: int = 0) -> dict[str, np.ndarray]:
    """The clip's per-frame arrays: smooth random motion (so Table 1's motion columns say yes)."""
    rng = np.random.default_rng([seed, zlib.crc32(spec.key.encode())])
    n = spec.frames
    t = np.arange(n)[:, None] / FPS
    arrays = {}
    for name, width in COEFFICIENTS.items():
        phase = rng.uniform(0, 2 * np.pi, width)
        arrays[name] = (rng.normal(0, 0.3, width) + 0.3 * np.sin(2 * np.pi * 1.5 * t + phase)).astype(np.float32)
    return arrays


def write_clip_audio(path: Path, frames: int, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    n = expected_audio_samples(frames, FPS, SAMPLE_RATE)
    t = np.arange(n) / SAMPLE_RATE
    samples = 0.3 * np.sin(2 * np.pi * 220 * t) + 0.05 * rng.normal(size=n)
    write_wav(path, samples.astype(np.float32), SAMPLE_RATE)
    return path


def clip_members(spec: ClipSpec, workdir: Path, seed: int = 0, identity_shape: np.ndarray | None = None,
                 mp4: bytes | None = None, meta_extra: dict | None = None) -> dict[str, bytes]:
    arrays = clip_arrays(spec, seed)
    raw = {RAW_PREFIX + name: value + np.float32(0.01) for name, value in arrays.items()}
    n = spec.frames
    transform = np.tile(np.array([[2.0, 0, -10], [0, 2.0, -20], [0, 0, 1]], np.float32), (n, 1, 1))
    landmarks = np.full((n, 5, 2), 256.0, np.float32)
    audio = write_clip_audio(workdir / f"{spec.key}.wav", n, seed)
    meta = {"key": spec.key, "video_id": spec.key.rsplit("-", 1)[0], "clip_id": spec.key, "subject": spec.subject,
            "split": spec.split, "start_s": 0.0, "end_s": n / FPS, "source": f"videos/{spec.key}.mp4",
            "pack": {"name": "standin", "sha256": {"encoder": "0" * 64}}, "fingerprints": {"smooth": "f" * 16},
            "qa": {"verdict": "accepted", "flags": []}, "coefficients": "smoothed", **(meta_extra or {})}
    shape = identity_shape if identity_shape is not None else arrays["shape"][0]
    return build_sample(meta, audio, {**arrays, **raw, "identity_shape": shape, "identity_tex": arrays["tex"][0],
                                      "crop_transform": transform, "landmarks": landmarks}, mp4, SampleConfig())


def write_dataset(root: Path, specs: list[ClipSpec], workdir: Path, config: ShardConfig = ShardConfig(),
                  seed: int = 0, fingerprint: str = "test") -> list:
    """Shards for every split of specs and the index; returns the ShardInfos."""
    workdir.mkdir(parents=True, exist_ok=True)
    shards = []
    for split in sorted({s.split for s in specs}):
        chosen = {s.key: s for s in specs if s.split == split}
        with ShardWriter(root / split, split, config) as writer:
            for key in shard_order(chosen, config.order_seed):
                writer.write(key, clip_members(chosen[key], workdir, seed))
        shards += writer.shards
    write_index(root, shards, {"qa": {"accepted": len(specs)}}, fingerprint)
    return shards
