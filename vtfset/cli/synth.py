"""`vtfset synth`: a corpus of stand-in heads talking, with its ground truth (and truth shards)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from .common import CliError, say


def add_commands(sub: argparse._SubParsersAction) -> None:
    y = sub.add_parser("synth", help="render a corpus of stand-in heads talking, with ground truth")
    y.add_argument("--out", required=True, help="folder for videos/, truth/ and manifest.csv")
    y.add_argument("--subjects", type=int, default=3)
    y.add_argument("--utterances", type=int, default=2, help="videos per subject")
    y.add_argument("--fps", type=int, default=30)
    y.add_argument("--size", default="640x360", help="WIDTHxHEIGHT, both even")
    y.add_argument("--seconds", type=float, nargs=2, default=(3.0, 4.0), metavar=("MIN", "MAX"),
                   help="each video's length is drawn from this range")
    y.add_argument("--seed", type=int, default=0)
    y.add_argument("--truth-shards", default=None, metavar="DIR",
                   help="also write the corpus's ground truth as train/val/test shards here (for the trainer); "
                        "a new or empty folder")
    y.add_argument("--split", type=float, nargs=3, default=(0.8, 0.1, 0.1), metavar=("TRAIN", "VAL", "TEST"),
                   help="the truth shards' split shares (subject-disjoint; a 0 leaves that split out)")
    y.set_defaults(fn=cmd_synth)


def cmd_synth(args: argparse.Namespace) -> int:
    from ..synth.corpus import CorpusConfig, write_corpus

    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        raise CliError(f"--size {args.size!r}: expected WIDTHxHEIGHT, e.g. 640x360") from None
    if args.subjects < 1 or args.utterances < 1 or not 0 < args.seconds[0] <= args.seconds[1]:
        raise CliError("--subjects and --utterances must be at least 1 and --seconds MIN MAX positive, MIN <= MAX")
    config = CorpusConfig(subjects=args.subjects, utterances=args.utterances, fps=args.fps, size=(width, height),
                          seed=args.seed, seconds=tuple(args.seconds))
    ratios = dict(zip(("train", "val", "test"), args.split))
    if args.truth_shards:
        _check_truth_shards(Path(args.truth_shards), args.subjects, ratios, args.seed)
    started = time.perf_counter()
    try:
        manifest = write_corpus(args.out, config, progress=lambda vid, seconds: say(f"{vid}: {seconds:.1f} s"))
    except ValueError as e:
        raise CliError(str(e)) from None
    say(f"wrote {args.subjects * args.utterances} video(s) in {time.perf_counter() - started:.1f} s: "
          f"{manifest} (videos/, truth/ beside it)")
    if args.truth_shards:
        from ..dataset.from_truth import write_truth_shards

        shards = write_truth_shards(args.out, args.truth_shards, ratios=ratios, seed=args.seed)
        counts = ", ".join(f"{split} {sum(s.split == split for s in shards)}" for split in ("train", "val", "test"))
        say(f"truth shards (the corpus's own coefficients, no pipeline): {args.truth_shards} ({counts} shard(s))")
    return 0


def _check_truth_shards(folder: Path, subjects: int, ratios: dict[str, float], seed: int) -> None:
    """Before any video is rendered: the truth shards' folder is new or empty (stale shards of an
    older corpus would be read beside the new ones), and the subjects can fill every split."""
    from ..dataset.split import SplitError, SubjectInfo, assign_splits

    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
        raise CliError(f"--truth-shards {folder}: exists and is not an empty folder; choose a new one (its old "
                       "shards would be read beside the new)")
    try:
        assign_splits({f"s{i}": SubjectInfo(1, 1.0) for i in range(subjects)}, ratios, seed, "subjects")
    except SplitError as e:
        raise CliError(f"--truth-shards with --subjects {subjects}: {e} (or give --split TRAIN VAL TEST)") from None
