"""What every command module shares: the exit codes, the user-error type, printing."""

from __future__ import annotations

from ..config import ConfigError, build
from ..runner import cores
from ..settings import field_meta
from ..workspace import Workspace

EXIT_FAILED_ITEMS = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130
MAX_WORKERS_PER_CORE = 4  # more processes than this only thrash; --workers above it is refused


class CliError(Exception):
    """A user error: printed as one message, exit code EXIT_BAD_INPUT."""


def say(text: str = "") -> None:
    print(text, flush=True)


def print_summary(ws: Workspace, stages: dict) -> None:
    say(f"{'stage':<10}{'done':>7}{'failed':>8}{'pending':>9}{'blocked':>9}  outputs")
    for name, c in stages.items():
        if "refused" in c:
            say(f"{name:<10}  refused: {c['refused']}")
            continue
        if c.get("not_run"):
            say(f"{name:<10}  not run (another stage was refused)")
            continue
        say(f"{name:<10}{c['done']:>7}{c['failed']:>8}{c['pending']:>9}{c['blocked']:>9}  {ws.stage_dir(name)}")
        for reason, n in c["failure_reasons"]:
            say(f"{'':<10}  {n} failed: {reason}  (details: {ws.stage_dir(name) / '_failed'})")
        for upstream, n in c.get("blocked_by", []):
            say(f"{'':<10}  {n} blocked: their {upstream} result is missing (failed or not run there)")
        for reason, n in c.get("empty_reasons", []):
            say(f"{'':<10}  {n} done with nothing to show: {reason}")


def check_workers(workers: int | None) -> None:
    if workers is None:
        return
    limit = MAX_WORKERS_PER_CORE * cores()
    if not 0 <= workers <= limit:
        raise CliError(f"--workers {workers}: expected 0 (one per core) to {limit} "
                       f"({MAX_WORKERS_PER_CORE} x the {cores()} cores this process may use)")


def add_options(parser, cls: type) -> None:
    """One `--name` option per setting of a section, with its type, default and help from there."""
    defaults = cls()
    for name, meta in field_meta(cls).items():
        default = getattr(defaults, name)
        parser.add_argument(f"--{name.replace('_', '-')}", type=type(default), default=default,
                            help=f"{meta['help']} (default {default})")


def parse_options(cls: type, args) -> object:
    """The section from the options add_options made, checked; a bad value is one line naming it."""
    try:
        return build(cls, {name: getattr(args, name) for name in field_meta(cls)}, "--")
    except ConfigError as e:
        raise CliError(str(e)) from None
