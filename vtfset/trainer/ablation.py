"""The ablation table on a synthetic ground-truth corpus: full, w/o Dis., w/o WinT., w/o both,
beside the mean-motion and nearest-neighbour baselines, each trained from scratch with the same
seed and timed.

    python -m vtfset.trainer.ablation --out runs/ablation [--preset tiny] [--subjects 24 --utterances 6]
                                      [--only full wo-dis ...] [--seeds 3]

prints a markdown table and writes it, with the raw reports, to OUT/ablation.md and OUT/ablation.json.
With --seeds N each row is trained N times (seeds 0..N-1) and shows the mean and the standard
deviation over the seeds; "below mean" is the mouth error's reduction against the mean-motion
baseline, and its smallest value over the seeds is kept too (`below_mean_min`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from vtfset.heads.standin import EXPRESSION_NAMES
from vtfset.synth.motion import AUDIO_DRIVEN_EXPRESSION
from vtfset.trainer.config import ABLATIONS, FeatureConfig, preset
from vtfset.trainer.data import GROUPS, load_clips
from vtfset.trainer.eval import evaluate
from vtfset.trainer.features import audio_envelope
from vtfset.trainer.metrics import all_metrics
from vtfset.trainer.synthetic import SyntheticConfig, synthetic_samples
from vtfset.trainer.training import train

COLUMNS = (("pose_l2", "pose L2 (rad)"), ("mouth_l2", "mouth L2 (jaw+exp)"), ("below_mean", "below mean"),
           ("jaw_l2", "jaw L2 (rad)"), ("lips_l2", "lips L2"), ("detail_l2", "detail L2"), ("frechet", "FD"),
           ("diversity", "diversity"), ("audio_jaw_r", "audio-jaw r"), ("lve_mm", "LVE (mm)"), ("fdd_mm", "FDD (mm)"),
           ("mod_mm", "MOD (mm)"), ("ba", "BA"))
LABELS = {"full": "full (VividTalker)", "wo-dis": "w/o Dis.", "wo-wint": "w/o WinT.", "wo-both": "w/o both",
          "ceiling": "ceiling: audio-driven channels true, mean elsewhere",
          "vqvae_reconstruction": "full's VQ-VAEs on the real motion"}
# The channels vtfset.synth.motion drives from the audio: the jaw, its viseme components and the
# accent brows. Everything else in the expression (a slow random drift, blinks) and the detail
# code's per-subject offset carry no audio information.
AUDIO_DRIVEN = [*range(GROUPS["jaw"].start, GROUPS["jaw"].stop),
                *(GROUPS["exp"].start + EXPRESSION_NAMES.index(name) for name in AUDIO_DRIVEN_EXPRESSION)]


def audio_driven_ceiling(samples: list[dict], features: FeatureConfig = FeatureConfig()) -> dict[str, float]:
    """The metrics of an oracle that knows the audio-driven channels exactly and predicts the
    training mean for every other one: the best any audio-to-motion model can do on this corpus."""
    train, test = (load_clips(samples, split, features) for split in ("train", "test"))
    mean = np.concatenate([c.motion for c in train]).mean(0)
    scale = np.ones(mean.shape)
    for group in GROUPS.values():
        frames = np.concatenate([c.motion[:, group] for c in train])
        scale[group] = np.sqrt(np.mean((frames - frames.mean(0)) ** 2))
    oracle = []
    for clip in test:
        prediction = np.broadcast_to(mean, clip.motion.shape).copy()
        prediction[:, AUDIO_DRIVEN] = clip.motion[:, AUDIO_DRIVEN]
        oracle.append(prediction)
    envelopes = [audio_envelope(c.audio, c.frames, features) for c in test]
    return all_metrics(oracle, [c.motion for c in test], envelopes, features.fps, scale)


def summarise(runs: list[dict]) -> dict:
    """One row from the runs of several seeds: each figure's mean, its standard deviation over the
    seeds (`<figure>_sd`, 0 for one seed) and the smallest reduction below the mean (`below_mean_min`)."""
    row: dict = {"seeds": len(runs)}
    for key in runs[0]:
        values = [r[key] for r in runs if isinstance(r.get(key), (int, float))]
        if len(values) == len(runs):
            row[key] = float(np.mean(values))
            row[f"{key}_sd"] = float(np.std(values, ddof=1)) if len(values) > 1 else 0.0
    if "below_mean" in row:
        row["below_mean_min"] = min(r["below_mean"] for r in runs)
    return row


def run_ablations(out: Path, base: str = "tiny", corpus: SyntheticConfig = SyntheticConfig(subjects=24, utterances=6,
                  test_subjects=4, val_subjects=2), ablations=tuple(ABLATIONS), seeds: int = 1, log=print) -> dict:
    samples = synthetic_samples(corpus)
    results = {"corpus": corpus.__dict__, "preset": base, "seeds": seeds, "rows": {}, "per_seed": {}}
    baseline_mouth = None
    for ablation in ablations:
        runs = []
        for seed in range(seeds):
            config = dataclasses.replace(preset(base, ablation), seed=seed)
            folder = out / (config.name if seed == 0 else f"{config.name}-seed{seed}")
            started = time.perf_counter()
            train(samples, config, folder, log=log)
            seconds = time.perf_counter() - started
            first = baseline_mouth is None
            report = evaluate(folder, samples, split="test", baselines=first)
            if first:
                baseline_mouth = report["mean_motion"]["mouth_l2"]
                for name in ("mean_motion", "nearest_neighbour"):
                    results["rows"][name] = {**report[name], "below_mean": 1 - report[name]["mouth_l2"] / baseline_mouth}
                results["real"] = report["real"]
                results["test"] = {k: report[k] for k in ("clips", "frames", "subjects")}
            if ablation == ablations[0] and seed == 0:
                results["rows"]["vqvae_reconstruction"] = {
                    **report["vqvae_reconstruction"],
                    "below_mean": 1 - report["vqvae_reconstruction"]["mouth_l2"] / baseline_mouth}
            runs.append({**report["model"], "train_seconds": seconds,
                         "below_mean": 1 - report["model"]["mouth_l2"] / baseline_mouth})
        results["per_seed"][ablation] = runs
        results["rows"][ablation] = summarise(runs)
    ceiling = audio_driven_ceiling(samples)
    results["rows"]["ceiling"] = {**ceiling, "below_mean": 1 - ceiling["mouth_l2"] / baseline_mouth}
    return results


def markdown(results: dict) -> str:
    head = "| method | " + " | ".join(label for _, label in COLUMNS) + " | train time |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
    for name, row in results["rows"].items():
        label = LABELS.get(name, name.replace("_", " "))
        cells = [_cell(row, key) for key, _ in COLUMNS]
        seconds = row.get("train_seconds")
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {f'{seconds / 60:.1f} min' if seconds else '-'} |")
    real = results.get("real", {})
    cells = {"diversity": real.get("diversity"), "audio_jaw_r": real.get("audio_jaw_r"), "ba": real.get("ba")}
    lines.append("| real motion | " + " | ".join(_cell(cells, key) for key, _ in COLUMNS) + " | |")
    return "\n".join(lines)


def _cell(row: dict, key: str) -> str:
    value = row.get(key)
    if value is None:
        return ""
    text = f"{100 * value:.1f}%" if key == "below_mean" else f"{value:.4g}"
    spread = row.get(f"{key}_sd")
    if row.get("seeds", 1) > 1 and spread is not None:
        text += f" ± {100 * spread:.1f}" if key == "below_mean" else f" ± {spread:.2g}"
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--subjects", type=int, default=24)
    parser.add_argument("--utterances", type=int, default=6)
    parser.add_argument("--only", nargs="*", default=list(ABLATIONS), choices=list(ABLATIONS))
    parser.add_argument("--seeds", type=int, default=1, help="train each row with seeds 0..N-1; mean and spread")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds {args.seeds}: expected at least 1")
    corpus = SyntheticConfig(subjects=args.subjects, utterances=args.utterances, test_subjects=4, val_subjects=2)
    results = run_ablations(args.out, args.preset, corpus, tuple(args.only), seeds=args.seeds)
    table = markdown(results)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "ablation.json").write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
    (args.out / "ablation.md").write_text(table + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
