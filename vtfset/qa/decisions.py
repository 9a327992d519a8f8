"""Reviewers' decisions: an append-only log, `qa/decisions.jsonl`, one JSON object per line.

    {"clip": "synth-s001-u01-000", "verdict": "reject", "note": "jaw lags", "time": "2026-...Z", "reviewer": "ana"}

Each decision is one os.write of one whole line to a file opened with O_APPEND, then fsync: the
kernel places an O_APPEND write at the end atomically, so concurrent writers never interleave
within a line, and a crash can at worst leave the last line cut short (an advisory lock serialises
writers while each checks for such a fragment). Loading keeps the last
decision per clip (a changed mind is a new line; nothing is rewritten) and skips a cut-short or
otherwise unreadable line with a warning naming the file and line.
"""

from __future__ import annotations

import fcntl
import json
import os
import stat
import warnings
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterable

VERDICTS = ("accept", "reject")
DECISIONS_FILE = Path("qa") / "decisions.jsonl"
MAX_NOTE_CHARS = 2000


class DecisionError(ValueError):
    pass


class DecisionLogWarning(UserWarning):
    pass


@dataclass(frozen=True)
class Decision:
    clip: str
    verdict: str
    note: str
    time: str  # ISO 8601, UTC
    reviewer: str

    def validate(self, known_clips: Iterable[str] | None = None) -> None:
        if not isinstance(self.clip, str) or not self.clip:
            raise DecisionError("a decision needs a clip id")
        if known_clips is not None and self.clip not in set(known_clips):
            raise DecisionError(f"clip {self.clip!r} is not a clip of this workspace")
        if self.verdict not in VERDICTS:
            raise DecisionError(f"verdict {self.verdict!r}: expected one of {', '.join(VERDICTS)}")
        if not isinstance(self.note, str) or len(self.note) > MAX_NOTE_CHARS:
            raise DecisionError(f"note must be text of at most {MAX_NOTE_CHARS} characters")
        if not isinstance(self.reviewer, str):
            raise DecisionError("reviewer must be text")


def now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def decisions_path(workspace_root: str | os.PathLike[str]) -> Path:
    return Path(workspace_root) / DECISIONS_FILE


def append_decision(path: str | os.PathLike[str], decision: Decision,
                    known_clips: Iterable[str] | None = None) -> Decision:
    """Validate and append one decision as one atomic line; returns it."""
    decision.validate(known_clips)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    line = (json.dumps(asdict(decision), ensure_ascii=False, sort_keys=True) + "\n").encode("utf-8")
    fd = _open_log(path, os.O_RDWR | os.O_APPEND | os.O_CREAT)  # read: to check the last byte
    try:
        # The lock makes the check of the last byte and the write one step among writers that use
        # this function: without it a writer could see another's line half copied and take it for
        # a fragment. The write itself needs no lock to stay whole (O_APPEND).
        fcntl.flock(fd, fcntl.LOCK_EX)
        if _ends_mid_line(fd):
            # A crash cut the last line short: start ours on a fresh line, so it is not glued onto
            # the fragment (the fragment is then skipped on load, ours is kept).
            line = b"\n" + line
        written = os.write(fd, line)
        if written != len(line):
            raise OSError(f"{path}: short write ({written} of {len(line)} bytes)")
        os.fsync(fd)
    finally:
        os.close(fd)
    return decision


class DecisionLogError(OSError):
    """The decision log exists but cannot be used: the clips' verdicts are unknown, not "unreviewed"."""


def _open_log(path: Path, flags: int) -> int:
    """The log's descriptor, refusing a symbolic link (which could point anywhere outside the
    workspace) and anything that is not a readable plain file."""
    try:
        fd = os.open(path, flags | os.O_NOFOLLOW, 0o644)
    except OSError as e:
        if path.is_symlink():
            raise DecisionLogError(f"{path}: is a symbolic link; the decision log must be a plain file in the "
                                   "workspace (replace the link by the file it points to)") from None
        raise DecisionLogError(f"{path}: cannot open the decision log ({e.strerror}); the verdicts it holds are "
                               "unknown until it can be read") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise DecisionLogError(f"{path}: is not a plain file; the decision log must be one")
    return fd


def _ends_mid_line(fd: int) -> bool:
    size = os.fstat(fd).st_size
    return size > 0 and os.pread(fd, 1, size - 1) != b"\n"


def load_decisions(path: str | os.PathLike[str]) -> dict[str, Decision]:
    """The last decision per clip; a missing file is no decisions. Bad lines are skipped with a
    warning; a log that exists but cannot be read (or is a link, or no plain file) is an error
    (DecisionLogError), never "every clip unreviewed"."""
    path = Path(path)
    if not path.exists() and not path.is_symlink():
        return {}
    latest: dict[str, Decision] = {}
    with os.fdopen(_open_log(path, os.O_RDONLY), "rb") as f:
        for number, raw in enumerate(f, 1):
            if not raw.strip():
                continue
            try:
                fields = json.loads(raw.decode("utf-8"))
                decision = Decision(**{k: fields[k] for k in ("clip", "verdict", "note", "time", "reviewer")})
                decision.validate()
            except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, DecisionError) as e:
                cut = "" if raw.endswith(b"\n") else " (cut short: the last write did not finish)"
                warnings.warn(f"{path}:{number}: skipped an unreadable decision{cut}: {e}", DecisionLogWarning,
                              stacklevel=2)
                continue
            latest[decision.clip] = decision
    return latest


def write_export(path: str | os.PathLike[str], lists: dict[str, list[str]]) -> Path:
    """Write export()'s lists as JSON (atomically: temporary name, fsync, rename), with counts."""
    from vtfset.atomic import atomic_write_json

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, {**lists, "counts": {k: len(v) for k, v in lists.items()}})
    return path


def export(decisions: dict[str, Decision], clips: Iterable[str]) -> dict[str, list[str]]:
    """Accepted, rejected and unreviewed clip ids (sorted) among `clips`; decisions on clips not in
    `clips` (since removed from the workspace) are left out."""
    accepted, rejected, unreviewed = [], [], []
    for clip in sorted(set(clips)):
        decision = decisions.get(clip)
        if decision is None:
            unreviewed.append(clip)
        elif decision.verdict == "accept":
            accepted.append(clip)
        else:
            rejected.append(clip)
    return {"accepted": accepted, "rejected": rejected, "unreviewed": unreviewed}
