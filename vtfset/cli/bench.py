"""`vtfset bench ...`: the speed, memory and accuracy benchmarks (figures in docs/benchmarks.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..bench import KINDS as BENCH_KINDS
from .common import CliError


def add_commands(sub: argparse._SubParsersAction) -> None:
    b = sub.add_parser("bench", help="speed and memory benchmarks (figures in docs/benchmarks.md)")
    b.add_argument("kind", choices=list(BENCH_KINDS), help="what to measure")
    b.add_argument("--json", action="store_true")
    b.add_argument("--workdir", default="vtfset-bench", help="where the generated inputs are kept")
    b.add_argument("--repeats", type=int, default=3)
    b.add_argument("--encoder", choices=["standin", "deca-sized"], default="standin",
                   help="pipeline bench: the bundled encoder, or a DECA-sized one (random weights)")
    b.add_argument("--precision", choices=["fp32", "int8", "fp16"], default="fp32",
                   help="pipeline bench: encoder precision (fp16 is meant for a GPU)")
    b.add_argument("--corpus", default=None,
                   help="fit bench: a folder with manifest.csv (e.g. real videos) instead of the synthetic corpus")
    b.set_defaults(fn=cmd_bench, extra="tools")


def cmd_bench(args: argparse.Namespace) -> int:
    from ..bench import main as bench_main

    if args.repeats < 1:
        raise CliError(f"--repeats {args.repeats}: expected at least 1 (each figure is the median of the repeats)")
    from ..bench.common import BenchFolderError

    try:
        return bench_main(args.kind, args.json, Path(args.workdir), args.repeats, args.encoder, args.precision,
                          corpus=Path(args.corpus) if args.corpus else None)
    except BenchFolderError as e:
        raise CliError(str(e)) from None
