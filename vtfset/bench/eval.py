"""`vtfset bench eval`: how fast `vtfset eval` scores a run, on this machine.

Input, generated once and kept in the workdir: the ground-truth shards of the trainer's synthetic
corpus at the ablation corpus's size (EVAL_CORPUS: 24 subjects x 6 utterances, 18 / 2 / 4 subjects
in train / val / test), and a `tiny` run trained on them for one epoch of each phase. How well the
model learned does not change how fast it is scored: the same networks run on the same windows.

Figures, each the median of the repeats, all from the same run:
- the whole `evaluate` on the test split (the model, both baselines, the VQ-VAE diagnostic and
  the vertex metrics; the train split is read for the nearest-neighbour baseline): seconds and
  test clips/s;
- the model's predictions of the test clips as eval makes them (up to EVAL_BATCH clips in one
  autoregressive pass) and one clip at a time (today's networks, run as eval ran before it
  batched): clips/s, windows/s, and the ratio of the two;
- reading the shards (both splits one after the other, to the trainer's clips with their log-mel
  features). In the whole `evaluate` the train split is read in a second process beside the rest,
  so the two add up to more than the whole on a machine with a core to spare.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import time
from pathlib import Path

from ..trainer.synthetic import SyntheticConfig
from .common import step

EVAL_CORPUS = SyntheticConfig(subjects=24, utterances=6, seconds=(3.0, 4.0), seed=0, test_subjects=4, val_subjects=2)
EPOCHS = 1  # per training phase: the bench times scoring, not learning


def bench_eval(folder: Path, corpus: SyntheticConfig = EVAL_CORPUS, repeats: int = 3, config_name: str = "tiny",
               device: str | None = None) -> dict:
    """Measure; returns a JSON-able dict of the figures and what they were measured on."""
    from ..dataset.shards import read_index
    from ..trainer import checkpoint
    from ..trainer.data import load_clips
    from ..trainer.eval import EVAL_BATCH, evaluate
    from ..trainer.training import pick_device

    shards, run = _inputs(folder, corpus, config_name)
    dev = pick_device(device)
    model = checkpoint.load_model(run).to(dev)
    features, w = model.config.features, model.config.window
    test = load_clips(shards, "test", features)
    mels = [model.normaliser.mel(c.mel) for c in test]
    windows = sum(math.ceil(len(m) / w) for m in mels)

    def batched() -> None:
        for a in range(0, len(mels), EVAL_BATCH):
            model.predict_many(mels[a:a + EVAL_BATCH])

    def one_at_a_time() -> None:
        for mel in mels:
            model.predict(mel)

    def reading() -> None:
        load_clips(shards, "test", features)
        load_clips(shards, "train", features)

    def whole() -> None:
        evaluate(run, shards, device=str(dev))

    parts = {"whole": whole, "batched": batched, "one_at_a_time": one_at_a_time, "reading": reading}
    batched()  # warm-up: the first pass allocates
    seconds: dict[str, list[float]] = {name: [] for name in parts}
    for r in range(repeats):
        for name, body in parts.items():  # interleaved, so a noisy spell hits every part alike
            step(f"timing {name.replace('_', ' ')}, repeat {r + 1}/{repeats}")
            t0 = time.perf_counter()
            body()
            seconds[name].append(time.perf_counter() - t0)
    s = {name: statistics.median(values) for name, values in seconds.items()}
    train_clips = read_index(shards)["splits"]["train"]["samples"]
    return {
        "config": config_name, "device": str(dev), "repeats": repeats,
        "test_clips": len(test), "test_frames": int(sum(len(m) for m in mels)), "test_windows": windows,
        "train_clips": train_clips, "eval_batch": EVAL_BATCH,
        "evaluate_s": round(s["whole"], 3), "evaluate_clips_per_s": round(len(test) / s["whole"], 2),
        "reading_s": round(s["reading"], 3),
        "predictions_batched_s": round(s["batched"], 3),
        "predictions_batched_clips_per_s": round(len(test) / s["batched"], 2),
        "predictions_batched_windows_per_s": round(windows / s["batched"], 1),
        "predictions_one_at_a_time_s": round(s["one_at_a_time"], 3),
        "predictions_one_at_a_time_clips_per_s": round(len(test) / s["one_at_a_time"], 2),
        "batched_speedup": round(statistics.median(one / many for one, many in
                                                   zip(seconds["one_at_a_time"], seconds["batched"])), 2),
    }


def _inputs(folder: Path, corpus: SyntheticConfig, config_name: str) -> tuple[Path, Path]:
    """The truth shards and the run, made on the first call and kept (a run cut short resumes)."""
    from ..dataset.shards import INDEX
    from ..trainer.config import preset
    from ..trainer.synthetic import synthetic_samples, write_sample_shards
    from ..trainer.training import train

    name = f"{corpus.subjects}x{corpus.utterances}-seed{corpus.seed}"
    shards, run = folder / f"eval-truth-{name}", folder / f"eval-run-{config_name}-{name}"
    if not (shards / INDEX).is_file():
        step(f"writing the truth shards of {corpus.subjects} x {corpus.utterances} synthetic clips")
        write_sample_shards(synthetic_samples(corpus), shards)
    if not (run / "model.pt").is_file():
        step(f"training a {config_name} run for {EPOCHS} epoch of each phase")
        base = preset(config_name)
        config = dataclasses.replace(base, vqvae_optim=dataclasses.replace(base.vqvae_optim, epochs=EPOCHS),
                                     transformer_optim=dataclasses.replace(base.transformer_optim, epochs=EPOCHS))
        train(shards, config, run, log=lambda line: None)
    return shards, run


def eval_text(result: dict) -> str:
    return (f"eval of a {result['config']} run on {result['device']}: {result['test_clips']} test clips "
            f"({result['test_frames']} frames, {result['test_windows']} windows), {result['train_clips']} train clips "
            f"for the nearest-neighbour baseline\n"
            f"  whole evaluate: {result['evaluate_s']} s ({result['evaluate_clips_per_s']} clips/s); reading both "
            f"splits one after the other: {result['reading_s']} s\n"
            f"  predictions, {result['eval_batch']} clips per pass: {result['predictions_batched_s']} s "
            f"({result['predictions_batched_clips_per_s']} clips/s, {result['predictions_batched_windows_per_s']} "
            f"windows/s)\n"
            f"  predictions, one clip at a time: {result['predictions_one_at_a_time_s']} s "
            f"({result['predictions_one_at_a_time_clips_per_s']} clips/s); batched is "
            f"{result['batched_speedup']}x faster")
