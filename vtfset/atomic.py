"""Atomic files: written under a temporary name, fsynced, then renamed into place, so a reader sees
either the old file or the whole new one, never a part, even after a crash or a kill."""

from __future__ import annotations

import json
import math
import os
import uuid
from pathlib import Path
from typing import Any


def fsync_tree(path: Path) -> None:
    """fsync every file below path and every folder, so a rename publishes durable data."""
    for dirpath, _dirs, files in os.walk(path):
        for name in files:
            fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(Path(dirpath))


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # a full disk or a kill mid-write leaves no temporary behind
        raise
    fsync_dir(path.parent)


def plain_json(obj: Any) -> Any:
    """obj with NaN and infinities as null and -0.0 as 0.0: strict JSON that every reader accepts
    and that prints the same for the same numbers."""
    if isinstance(obj, float):
        return None if not math.isfinite(obj) else (0.0 if obj == 0 else obj)
    if isinstance(obj, dict):
        return {k: plain_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain_json(v) for v in obj]
    return obj


def dumps(obj: Any, sort_keys: bool = True, **kwargs: Any) -> str:
    """JSON text of obj as vtfset writes every record: strict (no NaN), keys sorted unless their
    order means something (the stages of `status --json`)."""
    return json.dumps(plain_json(obj), sort_keys=sort_keys, allow_nan=False, default=str, **kwargs)


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (dumps(obj, indent=2) + "\n").encode())


def read_json(path: Path) -> Any | None:
    """The JSON at path, or None when it is absent or unreadable (treated as not done)."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
