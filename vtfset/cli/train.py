"""`vtfset train`, `eval` and `animate`: the bundled trainer's commands. A workspace given as
`--shards` is resolved to its dataset folder here, so the trainer itself only ever reads a folder
of shards and imports nothing of the pipeline. Handlers raise TrainerError (a ValueError) for a
user error."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from ..recipe import dataset_root
from .outputs import check_output

VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv")


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("train", help="train the VividTalker model (VQ-VAEs, then the window transformer)")
    p.add_argument("--shards", required=True, help="a dataset folder (W/stats/dataset) or a workspace; its train/ "
                   "split is read")
    p.add_argument("--config", default="tiny", help="tiny, paper, <preset>-wo-dis|-wo-wint|-wo-both, or a .toml file")
    p.add_argument("--out", required=True, help="run folder (resumed when it holds checkpoints)")
    p.add_argument("--device", default=None, help="torch device (default: cuda when present, else cpu)")
    p.set_defaults(func=cmd_train, extra="train")

    p = subparsers.add_parser("eval", help="evaluate a run on a split, beside the mean-motion and retrieval baselines")
    p.add_argument("--run", required=True)
    p.add_argument("--shards", required=True, help="a dataset folder (W/stats/dataset) or a workspace")
    p.add_argument("--split", default="test")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--device", default=None, help="torch device (default: cuda when present, else cpu)")
    p.add_argument("--pack", default=None, help="the model pack the shards were made with (its head poses the "
                   "vertex metrics; default: the stand-in)")
    p.add_argument("--regions", default=None, help="FLAME_masks.pkl from the FLAME download: the lip and upper-face "
                   "regions of a deca pack's head (without it, LVE, FDD and MOD are unavailable on FLAME clips)")
    p.set_defaults(func=cmd_eval, extra="train")

    p = subparsers.add_parser("animate", help="animate the stand-in head from an audio file with a trained run")
    p.add_argument("--run", required=True)
    p.add_argument("--audio", required=True, help="any audio file PyAV reads (wav, flac, mp3, m4a; any rate)")
    p.add_argument("--out", required=True, help="output video, .mp4 (the coefficients go to the same name .npz)")
    p.add_argument("--force", action="store_true", help="replace an existing video and its .npz")
    p.set_defaults(func=cmd_animate, extra="train")


def cmd_train(args: argparse.Namespace) -> int:
    from ..trainer.config import RUN_FILE, load_config
    from ..trainer.training import train

    config = load_config(args.config)
    if not (Path(args.out) / RUN_FILE).is_file():  # a run folder resumes; anything else must be new or empty
        check_output(args.out, folder=True, in_workspace=True)
    started = time.perf_counter()
    path = train(dataset_root(args.shards, require_index=False), config, Path(args.out), log=lambda line: print(line, flush=True), device=args.device)
    print(f"trained {config.name} in {time.perf_counter() - started:.0f} s: {path} "
          f"(log {Path(args.out) / 'train-log.jsonl'}); evaluate with: vtfset eval --run {args.out} --shards {args.shards}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from ..trainer.eval import evaluate, format_report

    report = evaluate(Path(args.run), dataset_root(args.shards, require_index=False), split=args.split,
                      device=args.device, pack=args.pack, regions=args.regions)
    print(json.dumps(report, indent=2, sort_keys=True) if args.json else format_report(report))
    return 0


def cmd_animate(args: argparse.Namespace) -> int:
    from ..trainer.animation import animate
    from ..trainer.errors import TrainerError

    out = Path(args.out)
    if out.suffix.lower() not in VIDEO_SUFFIXES:
        raise TrainerError(f"--out {out}: expected a video file name ({', '.join(VIDEO_SUFFIXES)}); the "
                           "coefficients are written beside it as .npz")
    for target in (out, out.with_suffix(".npz")):
        check_output(target, force=args.force)
    video, npz = animate(Path(args.run), Path(args.audio), Path(args.out), log=lambda line: print(line, flush=True))
    print(f"animated {args.audio}: video {video}, coefficients {npz}")
    return 0
