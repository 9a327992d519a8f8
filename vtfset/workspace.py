"""The workspace: one folder per run target, laid out so that a directory listing explains the state.

    W/
      workspace.json            the recipe and manifest this workspace was last run with
      manifest.jsonl            the validated manifest rows (absolute paths)
      events.jsonl              append-only log: one line per item start, done or failure
      (W itself is flock()ed by the one runner working on it)
      <stage>/<item>/           a finished item: its outputs and record.json (written last)
      <stage>/_failed/<item>.json   the latest failure of an item that has no finished output
      <stage>/_retired/<item>-<run>/  a finished item its source no longer yields (kept, not counted)
      <stage>/.tmp/             work in progress; wiped when a run reaches that stage

An item folder only ever appears by renaming a complete, fsynced temporary folder into place, so a
folder that exists is finished work and a killed run leaves nothing half-written behind.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Any

from .atomic import (JSON_LIMIT, MANIFEST_LIMIT, UnreadableFile, atomic_write_bytes, atomic_write_json, dumps, fsync_dir,
                     fsync_tree, read_bounded, read_json)
from .manifest import SAFE_ID, SAFE_ID_TEXT

RECORD = "record.json"
FAILED = "_failed"
RETIRED = "_retired"
PREPARED = "_prepared.json"
STATS = "_stats.json"
TMP = ".tmp"


RECORD_KEYS = {"stage": str, "item": str, "fingerprint": str, "result": dict}
FAILURE_KEYS = {"stage": str, "item": str, "fingerprint": str, "reason": str}


class WorkspaceError(RuntimeError):
    """A workspace that cannot be used as it is; the message names the file."""


class WorkspaceBusy(WorkspaceError):
    pass


def _well_formed(obj: Any, keys: dict[str, type]) -> bool:
    return isinstance(obj, dict) and all(isinstance(obj.get(k), t) for k, t in keys.items())


class Workspace:
    def __init__(self, root: str | Path):
        self.root = Path(root).resolve()

    # -- layout ---------------------------------------------------------------------------------
    @property
    def snapshot_path(self) -> Path:
        return self.root / "workspace.json"

    @property
    def manifest_path(self) -> Path:
        return self.root / "manifest.jsonl"

    @property
    def events_path(self) -> Path:
        return self.root / "events.jsonl"

    def stage_dir(self, stage: str) -> Path:
        return self.root / stage

    def item_dir(self, stage: str, item: str) -> Path:
        if not SAFE_ID.match(item) or item.startswith(("_", ".")):
            # Ids come from manifests and records; one that could name a path outside W never does.
            raise WorkspaceError(f"damaged workspace: {self.root / stage}: item id {item!r} is not a safe name "
                                 f"({SAFE_ID_TEXT})")
        return self.root / stage / item

    def record_path(self, stage: str, item: str) -> Path:
        return self.item_dir(stage, item) / RECORD

    def failure_path(self, stage: str, item: str) -> Path:
        return self.item_dir(stage, item).parent / FAILED / f"{item}.json"

    def retire(self, stage: str, item: str, run: str) -> Path:
        """Move a finished item that nothing lists any more aside (kept, never deleted)."""
        target = self.root / stage / RETIRED / f"{item}-{run}"
        target.parent.mkdir(parents=True, exist_ok=True)
        os.rename(self.item_dir(stage, item), target)
        return target

    # -- what the runner keeps per stage: its prepared facts (`_prepared.json`: what `prepare` found
    # at the last run's start) and its figures (`_stats.json`: the last run that ran any of its items)
    def save_stage_file(self, stage: str, name: str, obj: dict) -> None:
        self.stage_dir(stage).mkdir(parents=True, exist_ok=True)
        atomic_write_json(self.stage_dir(stage) / name, obj)

    def load_stage_file(self, stage: str, name: str, limit: int = JSON_LIMIT) -> dict | None:
        """The stage's file `name` (PREPARED or STATS), or None when it is absent, damaged or over
        `limit` bytes."""
        obj = read_json(self.stage_dir(stage) / name, limit)
        return obj if isinstance(obj, dict) else None

    def tmp_dir(self, stage: str) -> Path:
        return self.root / stage / TMP

    # -- records ---------------------------------------------------------------------------------
    def record(self, stage: str, item: str) -> dict | None:
        """The item's record, or None when it is absent or damaged (the item then reruns)."""
        record = read_json(self.record_path(stage, item))
        return record if _well_formed(record, RECORD_KEYS) and isinstance(record["result"], dict) else None

    def failure(self, stage: str, item: str) -> dict | None:
        failure = read_json(self.failure_path(stage, item))
        return failure if _well_formed(failure, FAILURE_KEYS) else None

    def publish(self, stage: str, item: str, tmp: Path) -> Path:
        """Move a finished temporary item folder into place, replacing an older (stale) result."""
        final = self.item_dir(stage, item)
        fsync_tree(tmp)
        old = None
        if final.exists():
            old = tmp.parent / f"old-{item}-{uuid.uuid4().hex[:8]}"
            os.rename(final, old)
        os.rename(tmp, final)
        fsync_dir(final.parent)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        self.failure_path(stage, item).unlink(missing_ok=True)
        return final

    def log_event(self, **event: Any) -> None:
        """Append one line to events.jsonl; one write of a short line is atomic under O_APPEND."""
        line = dumps({"t": round(time.time(), 3), **event}) + "\n"
        fd = os.open(self.events_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, line.encode())
        finally:
            os.close(fd)

    def events(self) -> list[dict]:
        if not self.events_path.is_file():
            return []
        out = []
        for line in self.events_path.read_text(encoding="utf-8").splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:
                continue  # a line cut short by a kill mid-write is not an event
        return out

    # -- whole-workspace operations ---------------------------------------------------------------
    def lock(self) -> "WorkspaceLock":
        return WorkspaceLock(self.root)

    # -- the snapshot: what this workspace was last run with ----------------------------------------
    def is_workspace(self) -> bool:
        return self.snapshot_path.is_file()

    def check_confined(self, stages: list[str]) -> None:
        """Refuse a run whose workspace files or stage folders lead out of W (a symbolic link, or one
        on the way): a run writes, replaces and deletes inside them, and must never do so elsewhere."""
        for path in (self.snapshot_path, self.manifest_path, self.events_path, *map(self.stage_dir, stages)):
            if path.is_symlink() or (path.exists() and path.resolve().parent != self.root):
                raise WorkspaceError(f"{path} leads to {path.resolve()}, outside the workspace {self.root}: a run "
                                     "writes and deletes inside its stage folders, so each must be a real folder "
                                     "inside W; replace the link with a folder (the run wrote nothing)")

    def check_claimable(self) -> None:
        """Refuse a folder that holds someone else's files: runs publish and delete inside W."""
        if self.root.exists() and not self.root.is_dir():
            raise WorkspaceError(f"{self.root}: exists and is not a folder")
        if self.root.is_dir() and not self.is_workspace() and any(self.root.iterdir()):
            raise WorkspaceError(f"{self.root}: this folder is not empty and is not a vtfset workspace "
                                 "(no workspace.json); give an empty or new folder as --workdir")

    def save_snapshot(self, snapshot: dict, videos: list[dict]) -> None:
        atomic_write_json(self.snapshot_path, snapshot)
        atomic_write_bytes(self.manifest_path,
                           "".join(dumps(v) + "\n" for v in videos).encode())

    def load_snapshot(self) -> tuple[dict, list[dict]]:
        """The snapshot and the manifest rows; WorkspaceError when either is missing or damaged."""
        try:
            snapshot = json.loads(read_bounded(self.snapshot_path, JSON_LIMIT).decode("utf-8"))
        except UnreadableFile as e:  # a FIFO or a link to /dev/zero: say so, never wait or fill memory
            raise WorkspaceError(f"damaged workspace: {e}") from None
        except (OSError, ValueError):
            snapshot = None
        if not isinstance(snapshot, dict) or not isinstance(snapshot.get("config"), dict):
            raise WorkspaceError(f"{self.root}: not a vtfset workspace (no readable workspace.json); "
                                 "create one with `vtfset run`")
        rows = []
        try:
            lines = read_bounded(self.manifest_path, MANIFEST_LIMIT).decode("utf-8").splitlines()
        except UnreadableFile as e:
            raise WorkspaceError(f"damaged workspace: {e}") from None
        except (OSError, UnicodeDecodeError):
            raise WorkspaceError(f"damaged workspace: {self.manifest_path} is missing or unreadable") from None
        for n, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except ValueError:
                row = None
            if not isinstance(row, dict):
                raise WorkspaceError(f"damaged workspace: {self.manifest_path}:{n}: not a JSON object")
            rows.append(row)
        return snapshot, rows

    def clear_tmp(self, stage: str) -> None:
        shutil.rmtree(self.tmp_dir(stage), ignore_errors=True)


class WorkspaceLock:
    """An exclusive flock on the workspace folder itself: no file to delete around it, and the kernel
    drops it when the holder dies, even by SIGKILL."""

    def __init__(self, root: Path):
        self.root = root
        self.fd: int | None = None

    def __enter__(self) -> "WorkspaceLock":
        self.root.mkdir(parents=True, exist_ok=True)
        self.fd = os.open(self.root, os.O_RDONLY | os.O_DIRECTORY)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self.fd)
            self.fd = None
            raise WorkspaceBusy(f"{self.root}: another vtfset run is using this workspace") from None
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None
