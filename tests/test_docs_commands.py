"""Every `vtfset ...` command the README and docs/ show, in code blocks and inline, is one the
command line accepts: its subcommands exist, every option it names is that subcommand's, every
value it gives a choice option is allowed, and a complete command in a code block (no `[...]` or
`a|b` alternatives) parses as written. Inline mentions in prose (`vtfset stats`) name a command
without all its arguments, so they get the first checks only. Commands whose whole run a test can afford are also run end to
end elsewhere (the demo, synth, run, status, qa, shards, stats, train, eval, animate, bench,
models check / export-deca / embed-mesh / quantize); this test keeps the rest from drifting.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import re
import shlex
from pathlib import Path

import pytest

from vtfset.cli import build_parser

ROOT = Path(__file__).parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```[a-z]*\n(.*?)^```", re.S | re.M)
INLINE = re.compile(r"`(vtfset [^`]+)`")


def documented_commands() -> list[tuple[str, str, bool]]:
    """(where, command, whole) for every vtfset command line the pages show; whole: in a code
    block, meant to be typed as it stands."""
    found = []
    for page in PAGES:
        text = page.read_text(encoding="utf-8")
        for block in FENCE.findall(text):
            joined = re.sub(r"\\\n\s*", " ", block)  # shell line continuations
            for line in joined.splitlines():
                line = re.sub(r"^\s*\$\s+", "", line).strip()
                # A line may show several commands side by side, three or more spaces apart.
                for part in re.split(r"\s{3,}(?=vtfset |scripts/)", line.split("  #")[0]):
                    if part.startswith("vtfset "):
                        found.append((page.name, part.strip(), True))
        for prose in FENCE.sub("", text).splitlines():
            found.extend((page.name, command.replace(" / ", " | "), False) for command in INLINE.findall(prose)
                         if command != "vtfset ...")
    return found


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _options(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {flag: action for action in parser._actions for flag in action.option_strings}


def _is_placeholder(value: str) -> bool:
    return any(c.isupper() for c in value) or "<" in value or "..." in value


def problems(command: str, whole: bool = True) -> list[str]:
    """What the command line would refuse in `command`; [] when it is fine."""
    tokens = command.replace("[", " ").replace("]", " ").split()[1:]
    parser, parent, path = build_parser(), None, ["vtfset"]
    found: list[str] = []
    i = 0
    while i < len(tokens) and tokens[i] in _subparsers(parser):
        parent, parser = parser, _subparsers(parser)[tokens[i]]
        path.append(tokens[i])
        i += 1
    if path == ["vtfset"] and tokens[i:] and tokens[i] in _options(parser):  # vtfset --help, --version
        return []
    if _subparsers(parser):
        return [f"{' '.join(path)} needs a subcommand ({', '.join(_subparsers(parser))}), got {tokens[i:i + 1]}"]
    positional = [a for a in parser._actions if not a.option_strings and a.choices]
    first_free = True
    while i < len(tokens):
        token = tokens[i]
        if token == "|" and i + 1 < len(tokens) and parent is not None and tokens[i + 1] in _subparsers(parent):
            parser = _subparsers(parent)[tokens[i + 1]]  # `models check F | export-deca ...`
            path[-1] = tokens[i + 1]
            positional = [a for a in parser._actions if not a.option_strings and a.choices]
            first_free, i = True, i + 2
            continue
        if token.startswith("--"):
            flag = token.split("=")[0]
            options = _options(parser)
            if flag not in options:
                found.append(f"{' '.join(path)}: no option {flag}")
            else:
                action = options[flag]
                value = token.partition("=")[2] or (tokens[i + 1] if i + 1 < len(tokens) else "")
                if action.choices and value and not value.startswith("--") and not _is_placeholder(value):
                    bad = [v for v in value.split("|") if v not in action.choices]
                    if bad:
                        found.append(f"{' '.join(path)} {flag}: {', '.join(bad)} not among {list(action.choices)}")
        elif first_free and positional and token != "|":
            first_free = False
            bad = [v for v in token.split("|") if v not in positional[0].choices]
            if bad and not _is_placeholder(token):
                found.append(f"{' '.join(path)}: {', '.join(bad)} not among {list(positional[0].choices)}")
        i += 1
    complete = whole and not any(mark in command for mark in ("[", "|", "...", "<"))
    if complete and not found:
        with contextlib.redirect_stderr(io.StringIO()) as said:
            try:
                build_parser().parse_args(shlex.split(command)[1:])
            except SystemExit:
                found.append(f"does not parse: {said.getvalue().strip().splitlines()[-1]}")
    return found


COMMANDS = documented_commands()


def test_the_pages_show_commands():
    """The extraction finds the commands (a change to how pages write them must not empty this test)."""
    pages = {page for page, _, _ in COMMANDS}
    assert len(COMMANDS) >= 60 and {"README.md", "deca.md", "qa-guide.md", "trainer.md"} <= pages


@pytest.mark.parametrize("where,command,whole", COMMANDS, ids=[f"{p}:{c[:60]}" for p, c, _ in COMMANDS])
def test_every_documented_command_is_one_the_cli_accepts(where, command, whole):
    assert problems(command, whole) == [], f"{where}: {command}"


def test_the_checker_catches_what_drifts():
    assert problems("vtfset run --pipline P --manifest M --workdir W") == ["vtfset run: no option --pipline"]
    assert problems("vtfset bench media|gpu") == ["vtfset bench: gpu not among " + str(
        ["media", "encoder", "accuracy", "render", "pipeline", "fit", "eval"])]
    assert problems("vtfset models frobnicate") != []
    assert problems("vtfset run --executor local|spark") != []
    assert problems("vtfset synth --out D --seconds 3") != []  # complete, and --seconds takes two
    assert problems("vtfset models check F.onnx | export-deca --checkpoint C --flame F --out D") == []
