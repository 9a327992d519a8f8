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
    y.add_argument("--pin", action="append", default=[], metavar="SUBJECT=SPLIT",
                   help="put a subject (synth-s001, ...) in a split: the manifest's split column, which the "
                        "pipeline's split stage and the truth shards keep; repeatable")
    y.set_defaults(fn=cmd_synth)


def cmd_synth(args: argparse.Namespace) -> int:
    from ..synth.corpus import CorpusConfig, write_corpus

    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        raise CliError(f"--size {args.size!r}: expected WIDTHxHEIGHT, e.g. 640x360") from None
    if args.subjects < 1 or args.utterances < 1 or not 0 < args.seconds[0] <= args.seconds[1]:
        raise CliError("--subjects and --utterances must be at least 1 and --seconds MIN MAX positive, MIN <= MAX")
    pins = _pins(args.pin, args.subjects)
    config = CorpusConfig(subjects=args.subjects, utterances=args.utterances, fps=args.fps, size=(width, height),
                          seed=args.seed, seconds=tuple(args.seconds), pins=pins)
    ratios = dict(zip(("train", "val", "test"), args.split))
    if args.truth_shards:
        _check_truth_shards(Path(args.truth_shards), args.subjects, ratios, args.seed, pins)
    started = time.perf_counter()
    try:
        manifest = write_corpus(args.out, config, progress=lambda vid, seconds: say(f"{vid}: {seconds:.1f} s"),
                                frames=lambda vid, done, total: say(f"{vid}: {done}/{total} frames"))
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


def _pins(given: list[str], subjects: int) -> dict[str, str]:
    """--pin SUBJECT=SPLIT arguments as {subject: split}, refused in one line before any rendering."""
    from ..manifest import SPLITS
    from ..synth.corpus import subject_ids

    known = subject_ids(subjects)
    pins: dict[str, str] = {}
    for text in given:
        subject, _, split = text.partition("=")
        if subject not in known or split not in SPLITS:
            raise CliError(f"--pin {text!r}: expected SUBJECT=SPLIT with SUBJECT one of {known[0]} .. {known[-1]} "
                           f"and SPLIT one of {', '.join(SPLITS)}")
        if pins.get(subject, split) != split:
            raise CliError(f"--pin: subject {subject} pinned to both {pins[subject]} and {split}")
        pins[subject] = split
    return pins


def _check_truth_shards(folder: Path, subjects: int, ratios: dict[str, float], seed: int,
                        pins: dict[str, str]) -> None:
    """Before any video is rendered: the truth shards' folder is new or empty (stale shards of an
    older corpus would be read beside the new ones), and the subjects can fill every split."""
    from ..dataset.split import SplitError, SubjectInfo, assign_splits
    from ..synth.corpus import subject_ids

    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
        raise CliError(f"--truth-shards {folder}: exists and is not an empty folder; choose a new one (its old "
                       "shards would be read beside the new)")
    try:
        assign_splits({s: SubjectInfo(1, 1.0, pins.get(s)) for s in subject_ids(subjects)},
                      ratios, seed, "subjects")
    except SplitError as e:
        raise CliError(f"--truth-shards with --subjects {subjects}: {e} (or give --split TRAIN VAL TEST, "
                       "or --pin SUBJECT=SPLIT)") from None
