"""`vtfset shards validate` and `vtfset stats`: checking and describing a finished dataset."""

from __future__ import annotations

import argparse

from ..recipe import dataset_root
from ..atomic import dumps
from .common import CliError, say


def add_commands(sub: argparse._SubParsersAction) -> None:
    sh = sub.add_parser("shards", help="check a dataset's shards")
    shards = sh.add_subparsers(dest="shards_command", required=True)
    sv = shards.add_parser("validate", help="checksums, schema, shapes, audio length, NaN, duplicates, leaks")
    sv.add_argument("dir", help="a dataset folder (W/stats/dataset) or a workspace")
    sv.set_defaults(fn=cmd_shards_validate)
    st = sub.add_parser("stats", help="a dataset's Table 1 row, per-split counts and histograms")
    st.add_argument("dir", help="a dataset folder (W/stats/dataset) or a workspace")
    st.add_argument("--format", choices=["md", "json"], default="md")
    st.add_argument("--name", default=None, help="the dataset's name in the table")
    st.set_defaults(fn=cmd_stats)


def cmd_shards_validate(args: argparse.Namespace) -> int:
    from ..dataset.validate import iter_problems

    root = dataset_root(args.dir)
    problems = 0
    for problem in iter_problems(root):
        problems += 1
        say(str(problem))
    say(f"{root}: {'no problems' if not problems else f'{problems} problem(s)'}")
    return 1 if problems else 0


def cmd_stats(args: argparse.Namespace) -> int:
    from ..dataset.stats import dataset_stats, to_markdown

    root = dataset_root(args.dir)
    try:
        stats = dataset_stats(root, name=args.name)
    except ValueError as e:  # a damaged index, shard or sample: its message names the file
        hint = "" if "shards validate" in str(e) else f"; `vtfset shards validate {args.dir}` lists every problem"
        raise CliError(f"{e}{hint}") from None
    print(dumps(stats, indent=2) if args.format == "json" else to_markdown(stats))
    return 0
