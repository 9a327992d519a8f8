"""From shard samples (SAMPLE.md dicts) to the trainer's per-clip arrays, and the training-set
normalisation statistics that travel with a model.

Motion is one 184-channel vector per frame, in this order:
    global rotation 3 | jaw 3 | expression 50 | detail 128
The pose stream is channels 0:3, the mouth stream 3:184 (jaw + exp + detail = 181). Each group is
normalised by the training set: per channel the mean is removed, and the group is divided by one
scale (its RMS deviation over all its channels), so channels keep their relative sizes inside a
group (an expression component that hardly moves stays small) while groups with different units
(radians, expression coefficients, detail codes) become comparable.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from vtfset.dataset.schema import SAMPLE
from vtfset.dataset.shards import INDEX
from vtfset.trainer.config import FeatureConfig
from vtfset.trainer.errors import TrainerError
from vtfset.trainer.features import log_mel_frames

GROUPS: dict[str, slice] = {"global": slice(0, 3), "jaw": slice(3, 6), "exp": slice(6, 56), "detail": slice(56, 184)}
N_MOTION = 184
POSE_STREAM = slice(0, 3)
MOUTH_STREAM = slice(3, 184)
ALL_STREAM = slice(0, 184)


def stream_groups(stream: slice) -> list[slice]:
    """The groups inside a stream, as slices of the stream's own channels."""
    out = []
    for group in GROUPS.values():
        start, stop = max(group.start, stream.start), min(group.stop, stream.stop)
        if start < stop:
            out.append(slice(start - stream.start, stop - stream.start))
    return out


def group_balanced(per_channel_error, groups: list[slice]):
    """The mean over groups of each group's mean error: every group (jaw 3, exp 50, detail 128)
    weighs the same in a loss, whatever its channel count. Without it the 128 detail channels,
    mostly a per-subject constant, take 71% of the mouth stream's loss and the VQ-VAE spends its
    codes on them and none on the jaw."""
    return sum(per_channel_error[..., g].mean() for g in groups) / len(groups)


@dataclass
class Clip:
    key: str
    subject: str
    split: str
    motion: np.ndarray  # N x 184 float32, raw units
    audio: np.ndarray  # 16 kHz mono float32
    mel: np.ndarray  # N x n_mels float32, raw log-mel
    head: str = "unknown"  # the head the coefficients drive: "standin", or the pack's kind (deca: FLAME)

    @property
    def frames(self) -> int:
        return len(self.motion)


# What the trainer reads of a sample's npz, and their widths, in the motion vector's order.
MOTION_ARRAYS = {name: SAMPLE.array(name).shape[1] for name in ("pose", "exp", "detail")}


def motion_from_npz(npz: dict[str, np.ndarray], where: str = "sample") -> np.ndarray:
    """N x 184 motion from a sample's npz arrays (pose N x 6, exp N x 50, detail N x 128)."""
    for name, width in MOTION_ARRAYS.items():
        if name not in npz:
            raise TrainerError(f"{where}: npz lacks {name!r} (expected N x {width})")
        if npz[name].ndim != 2 or npz[name].shape[1] != width:
            raise TrainerError(f"{where}: npz {name!r} is {npz[name].shape}, expected N x {width}")
    if len({len(npz[name]) for name in MOTION_ARRAYS}) > 1:
        raise TrainerError(f"{where}: {', '.join(MOTION_ARRAYS)} differ in frame count")
    return np.concatenate([npz[name] for name in MOTION_ARRAYS], 1).astype(np.float32)


def motion_to_arrays(motion: np.ndarray) -> dict[str, np.ndarray]:
    """The inverse of motion_from_npz: pose N x 6, exp N x 50, detail N x 128."""
    parts = np.split(motion, np.cumsum(list(MOTION_ARRAYS.values()))[:-1], axis=1)
    return {name: part.astype(np.float32) for name, part in zip(MOTION_ARRAYS, parts)}


def clip_from_sample(sample: dict, features: FeatureConfig) -> Clip:
    key = str(sample.get("__key__", "?"))
    meta = sample.get("json", {})
    if not isinstance(meta, dict):
        raise TrainerError(f"sample {key}: its json is a {type(meta).__name__}, expected an object "
                           "(`vtfset shards validate` checks the dataset)")
    if int(sample.get("sample_rate", features.sample_rate)) != features.sample_rate:
        raise TrainerError(f"sample {key}: audio at {sample['sample_rate']} Hz, expected {features.sample_rate}")
    fps = meta.get("fps", features.fps)
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not abs(fps - features.fps) <= 1e-6:
        raise TrainerError(f"sample {key}: {fps!r} fps, expected {features.fps}")
    motion = motion_from_npz(sample["npz"], f"sample {key}")
    audio = np.asarray(sample["audio"], np.float32).reshape(-1)
    # A NaN trains to NaN weights without a word (and exit 0): refuse it here, naming where it is.
    for what, values in (("motion", motion), ("audio", audio)):
        bad = ~np.isfinite(values)
        if bad.any():
            first = int(np.argwhere(bad)[0][0])
            raise TrainerError(f"sample {key}: its {what} has {int(bad.sum())} non-finite value(s), the first at "
                               f"{'frame' if what == 'motion' else 'audio sample'} {first}; the trainer reads only "
                               "finite data (vtfset shards validate checks the dataset)")
    return Clip(key=key, subject=str(meta.get("subject", key)), split=str(meta.get("split", "train")),
                motion=motion, audio=audio, mel=log_mel_frames(audio, len(motion), features), head=head_of(meta))


def head_of(meta: dict) -> str:
    """Which head a sample's coefficients drive, from its json's pack: a pipeline sample names the
    pack's kind, a truth sample the corpus's head."""
    pack = meta.get("pack") if isinstance(meta.get("pack"), dict) else {}
    if pack.get("kind") == "standin" or str(pack.get("head") or "").startswith("standin"):
        return "standin"
    return str(pack.get("kind") or "unknown")


def iter_shard_samples(root: str | Path, split: str) -> Iterator[dict]:
    """The samples of one split of a shard set through the dataset's reader, which reads a dataset
    through its index and only what it vouches for (vtfset.dataset.reader), or root/<split>/*.tar
    where there is no index (shards made in memory by tests and tools)."""
    from vtfset.dataset.format import SampleError
    from vtfset.dataset.reader import DatasetRefused, iter_samples
    from vtfset.dataset.shards import TarMemberError

    root = Path(root)
    if not root.is_dir():
        raise TrainerError(f"{root}: no such shard directory")
    if not (root / INDEX).is_file():
        if not sorted((root / split).glob("*.tar")):
            raise TrainerError(f"{root}: no {split} shards (expected {root / split / (split + '-000000.tar')})")
        root = root / split
    samples = iter_samples(root, split, arrays=MOTION_ARRAYS)
    while True:
        try:
            sample = next(samples, None)
        except (DatasetRefused, TarMemberError, SampleError) as e:  # truncated shards, links, bad audio, ...
            hint = "" if "shards validate" in str(e) else " (`vtfset shards validate` lists every problem)"
            raise TrainerError(f"{e}{hint}") from None
        if sample is None:
            return
        yield sample


def load_clips(samples_or_shards: str | Path | Iterable[dict], split: str, features: FeatureConfig) -> list[Clip]:
    """Clips of a split: from a shard root, or from in-memory samples (those whose json split matches;
    samples without a split count as train)."""
    if isinstance(samples_or_shards, (str, Path)):
        clips = [clip_from_sample(s, features) for s in iter_shard_samples(samples_or_shards, split)]
        where = f"{samples_or_shards}/{split}"
    else:
        clips = [clip_from_sample(s, features) for s in samples_or_shards
                 if str(s.get("json", {}).get("split", "train")) == split]
        where = f"the given samples (split {split})"
    if not clips:
        raise TrainerError(f"{where}: no clips")
    return sorted(clips, key=lambda c: c.key)


def without_detail_identity(clips: list[Clip]) -> list[Clip]:
    """Clips whose detail channels have their own per-clip mean replaced by the mean over all the
    clips' frames: the detail's motion, without whose face it is."""
    detail = GROUPS["detail"]
    overall = np.concatenate([c.motion[:, detail] for c in clips]).mean(0)
    out = []
    for clip in clips:
        motion = clip.motion.copy()
        motion[:, detail] += overall - motion[:, detail].mean(0)
        out.append(Clip(key=clip.key, subject=clip.subject, split=clip.split, motion=motion, audio=clip.audio,
                        mel=clip.mel))
    return out


@dataclass
class Normaliser:
    """Training-set statistics: motion per-channel mean and per-group scale, log-mel mean and std."""

    motion_mean: np.ndarray  # 184
    motion_scale: np.ndarray  # 184 (one value repeated over each group)
    mel_mean: np.ndarray  # n_mels
    mel_std: np.ndarray  # n_mels

    @classmethod
    def fit(cls, clips: list[Clip]) -> Normaliser:
        motion = np.concatenate([c.motion for c in clips]).astype(np.float64)
        mel = np.concatenate([c.mel for c in clips]).astype(np.float64)
        mean = motion.mean(0)
        scale = np.empty(N_MOTION)
        for group in GROUPS.values():
            rms = float(np.sqrt(np.mean((motion[:, group] - mean[group]) ** 2)))
            scale[group] = max(rms, 1e-6)
        return cls(motion_mean=mean.astype(np.float32), motion_scale=scale.astype(np.float32),
                   mel_mean=mel.mean(0).astype(np.float32), mel_std=np.maximum(mel.std(0), 1e-3).astype(np.float32))

    def motion(self, raw: np.ndarray) -> np.ndarray:
        return ((raw - self.motion_mean) / self.motion_scale).astype(np.float32)

    def unmotion(self, normalised: np.ndarray) -> np.ndarray:
        return (normalised * self.motion_scale + self.motion_mean).astype(np.float32)

    def mel(self, raw: np.ndarray) -> np.ndarray:
        return ((raw - self.mel_mean) / self.mel_std).astype(np.float32)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {name: torch.from_numpy(np.asarray(getattr(self, name))) for name in
                ("motion_mean", "motion_scale", "mel_mean", "mel_std")}

    @classmethod
    def from_state_dict(cls, state: dict[str, torch.Tensor]) -> Normaliser:
        return cls(**{name: state[name].numpy() for name in ("motion_mean", "motion_scale", "mel_mean", "mel_std")})
