"""The one check every command makes before it writes a file the user named (`--out`).

A command owns what it writes and nothing else. So an output is refused, in one line and before
anything is written, when it would land:

- inside a workspace's or a dataset's managed files (a folder at or above it is a workspace, with
  its `workspace.json`, or a dataset, with its `index.json`), where a file the runner or the readers trust would be replaced
  (`qa calibrate --out W/qa/decisions.jsonl --force` once replaced the decision log);
- inside the installed vtfset package (its bundled pack and recipes);
- on an existing file or a non-empty folder, unless the user said `--force`.

The path is judged where it really leads (symlinks resolved), so a link cannot carry an output
into any of those places. A command may name files of a workspace it writes itself (`qa export`'s
default `W/qa/export.json`): those it passes as `owned`.
"""

from __future__ import annotations

from pathlib import Path

from ..dataset.shards import INDEX
from ..workspace import Workspace

PACKAGE = Path(__file__).resolve().parent.parent


class OutputRefused(ValueError):
    """An output the command may not write; the message names it and what to do instead."""


def check_output(path: str | Path, *, force: bool = False, option: str = "--out", folder: bool = False,
                 owned: tuple[Path, ...] = (), in_workspace: bool = False) -> Path:
    """`path` if the command may write it (a file, or with `folder` a folder it fills); else
    OutputRefused. `in_workspace`: a folder of its own inside a workspace is the command's to make
    (a training run under W/train/, as the demo makes one); a dataset's files never are."""
    path = Path(path)
    real = path.resolve()
    if real in {Path(p).resolve() for p in owned}:
        return path
    if real == PACKAGE or PACKAGE in real.parents:
        raise OutputRefused(f"{option} {path}: inside the installed vtfset package ({PACKAGE}); write it elsewhere")
    for parent in (real, *real.parents):
        what = ("dataset" if (parent / INDEX).is_file() else
                "workspace" if not in_workspace and Workspace(parent).is_workspace() else None)
        if what is not None:
            raise OutputRefused(f"{option} {path}: inside the {what} {parent}, whose files vtfset manages; write it "
                                "outside it")
    if not force and real.exists() and (not folder or not real.is_dir() or any(real.iterdir())):
        kind = "a non-empty folder" if real.is_dir() else "exists"
        raise OutputRefused(f"{option} {path}: {kind}; choose another {option}, or --force to replace it")
    return path
