"""Ground-truth samples (the SAMPLE.md layout) straight from the synthetic corpus's generators,
without rendering: speech-like audio and the motion it drives, per subject and utterance. This is
what a shard set built with coefficients = "truth" holds, made in memory in a second.

    samples = synthetic_samples(SyntheticConfig(subjects=12, utterances=4))
    train = [s for s in samples if s["json"]["split"] == "train"]

Subjects, not utterances, are split (subject-disjoint train/val/test), as the split stage does.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vtfset.dataset.schema import SAMPLE
from vtfset.heads.layout import N_SHAPE
from vtfset.manifest import clip_id
from vtfset.heads.standin import N_ALBEDO, STANDIN_NAME
from vtfset.heads.standin_detail import N_DETAIL
from vtfset.synth import motion, speech


@dataclass(frozen=True)
class SyntheticConfig:
    subjects: int = 12
    utterances: int = 4
    seconds: tuple[float, float] = (3.0, 4.0)
    fps: float = 30.0
    seed: int = 0
    test_subjects: int = 2  # the last subjects go to test, the ones before them to val
    val_subjects: int = 1
    identity_std: float = 0.8
    detail_std: float = 0.5


def synthetic_samples(config: SyntheticConfig = SyntheticConfig()) -> list[dict]:
    speech_config = speech.SpeechConfig()
    rate = speech_config.sample_rate
    corpus_rng = np.random.default_rng(np.random.SeedSequence([config.seed, 0]))
    mixing = motion.detail_mixing(corpus_rng)
    samples = []
    for k in range(config.subjects):
        subject = f"synth-s{k + 1:03d}"
        split = ("test" if k >= config.subjects - config.test_subjects else
                 "val" if k >= config.subjects - config.test_subjects - config.val_subjects else "train")
        voice = speech.Voice.random(corpus_rng)
        shape = corpus_rng.normal(0, config.identity_std, N_SHAPE).astype(np.float32)
        tex = corpus_rng.normal(0, config.identity_std, N_ALBEDO).astype(np.float32)
        offset = corpus_rng.normal(0, config.detail_std, N_DETAIL).astype(np.float32)
        for u in range(config.utterances):
            rng = np.random.default_rng(np.random.SeedSequence([config.seed, 1, k, u]))
            n = int(round(rng.uniform(*config.seconds) * config.fps))
            seconds = n / config.fps
            times = np.arange(n) / config.fps
            plan = speech.plan_utterance(seconds, rng, speech_config)
            audio = speech.synthesise(plan, seconds, voice, rng, speech_config)
            track = motion.generate_motion(plan, times, rng, mixing, offset)
            key = clip_id(f"{subject}-u{u + 1:02d}", 0)
            npz = {
                "shape": np.broadcast_to(shape, (n, N_SHAPE)).copy(), "tex": np.broadcast_to(tex, (n, N_ALBEDO)).copy(),
                "exp": track.exp, "pose": track.pose, "detail": track.detail,
                "cam": np.tile(np.array([7.0, 0.0, 0.015], np.float32), (n, 1)),
                "light": np.zeros(SAMPLE.array("light").shape_of(n), np.float32), "identity_shape": shape,
                "identity_tex": tex,
                "crop_transform": np.tile(np.eye(3, dtype=np.float32), (n, 1, 1)),
                "landmarks": np.zeros(SAMPLE.array("landmarks").shape_of(n), np.float32), "time": times,
            }
            meta = {"key": key, "video_id": f"{subject}-u{u + 1:02d}", "clip_id": key, "subject": subject,
                    "split": split, "fps": config.fps, "sample_rate": rate, "frames": n, "audio_samples": len(audio),
                    "start_s": 0.0, "end_s": seconds, "source": "synthetic (in memory)", "coefficients": "truth",
                    "pack": {"name": "none (ground truth)", "head": STANDIN_NAME}, "fingerprints": {},
                    "qa": {"verdict": "unreviewed", "flags": []}}
            samples.append({"__key__": key, "json": meta, "npz": npz, "audio": audio, "sample_rate": rate})
    return samples


def write_sample_shards(samples: list[dict], root: str | Path) -> Path:
    """A shard set (root/<split>/<split>-NNNNNN.tar + index.json) of in-memory samples, through
    vtfset.dataset's writer: a ground-truth shard set without rendering a video."""
    from vtfset.dataset.format import build_sample
    from vtfset.dataset.shards import ShardWriter, shard_order, write_index

    root = Path(root)
    by_split: dict[str, dict[str, dict]] = {}
    for sample in samples:
        by_split.setdefault(sample["json"]["split"], {})[sample["__key__"]] = sample
    infos = []
    for split, members in sorted(by_split.items()):
        with ShardWriter(root / split, split) as writer:
            for key in shard_order(members):
                s = members[key]
                arrays = {name: value for name, value in s["npz"].items() if name != "time"}  # the builder's
                meta = {k: v for k, v in s["json"].items() if k not in ("frames", "audio_samples")}
                writer.write(key, build_sample(meta, (s["audio"], s["sample_rate"]), arrays))
        infos += writer.shards
    write_index(root, infos)
    return root
