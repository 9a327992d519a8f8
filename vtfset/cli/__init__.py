"""The `vtfset` command line. Each area's commands live in their own module (run, synth, models,
qa, dataset, train, bench), each with an
`add_commands(subparsers)` and handlers that return an exit code.

Exit codes: 0 done; 1 some items failed (their reasons are printed; `--allow-failures` makes that 0);
2 bad input or a refused run (the message names the file, key or row); 130 interrupted.
"""

from __future__ import annotations

import argparse
import sys

from .. import __version__
from ..config import ConfigError
from ..extras import missing_line
from ..manifest import ManifestError
from ..runner import Interrupted, StageRefused
from ..workspace import WorkspaceError
from . import bench, dataset, demo, models, qa, run, synth, train
from .common import EXIT_BAD_INPUT, EXIT_FAILED_ITEMS, EXIT_INTERRUPTED, CliError
from .outputs import OutputRefused

__all__ = ["EXIT_BAD_INPUT", "EXIT_FAILED_ITEMS", "EXIT_INTERRUPTED", "CliError", "build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vtfset", description="Build 3D talking-face datasets (3D-VTFSET recipe).")
    p.add_argument("--version", action="version", version=f"vtfset {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    for area in (run, demo, synth, models, qa, dataset, train, bench):
        area.add_commands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    from ..dataset.split import SplitError
    from ..qa.errors import ClipsIndexError
    from ..trainer.errors import TrainerError

    args = build_parser().parse_args(argv)
    try:
        return (getattr(args, "fn", None) or args.func)(args)
    except ManifestError as e:
        print(f"error: manifest {e.path} has {len(e.problems)} problem(s); nothing was written", file=sys.stderr)
        for problem in e.problems:
            print(f"  {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except StageRefused as e:
        print(f"error: {e}\nfinished work is kept; fix the cause and run again", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (ConfigError, CliError, WorkspaceError, FileNotFoundError, ClipsIndexError, TrainerError,
            SplitError, OutputRefused) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except ModuleNotFoundError as e:  # a library of an extra that is not installed: one line, which extra
        line = missing_line(e, _command(args), getattr(args, "extra", None))
        if line is None:
            raise
        print(f"error: {line}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (Interrupted, KeyboardInterrupt):
        print("interrupted: finished items are kept; run the same command again to resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    except OSError as e:
        if isinstance(e, BrokenPipeError):
            raise  # the console script's business (vtfset/entry.py)
        # A full disk, a read-only workspace, a folder we may not write: one line, the file and why.
        where = f"{e.filename}: " if e.filename else ""
        print(f"error: {where}{e.strerror or e}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _command(args: argparse.Namespace) -> str:
    """The command's words, e.g. `models export-deca`."""
    words = [args.command] + [value for key, value in sorted(vars(args).items())
                              if key.endswith("_command") and isinstance(value, str)]
    return " ".join(words)
