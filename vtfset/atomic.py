"""Atomic files: written under a temporary name, fsynced, then renamed into place, so a reader sees
either the old file or the whole new one, never a part, even after a crash or a kill."""

from __future__ import annotations

import errno
import json
import math
import os
import stat
import uuid
from pathlib import Path
from typing import Any

MB = 2 ** 20
# How much of each kind of file vtfset reads at most: a record, a stored fact or a stage's figures is
# a few KB, a recipe less; a manifest may list a million videos. A file past its limit, or one that is
# not a regular file (a FIFO would block the reader, /dev/zero would fill memory), is refused.
JSON_LIMIT = 64 * MB
RECIPE_LIMIT = 4 * MB
MANIFEST_LIMIT = 512 * MB


class UnreadableFile(ValueError):
    """A file that is not a regular file or is over its size limit; the message names it."""


def read_bounded(path: Path, limit: int) -> bytes:
    """A regular file's bytes, at most `limit`; UnreadableFile otherwise. Opened without blocking,
    so a FIFO is refused rather than waited on; read with a cap, so a file that grows (or a device)
    cannot exhaust memory."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as e:
        if e.errno in (errno.ENOENT, errno.ENOTDIR):  # absent, as the callers expect
            raise
        raise UnreadableFile(f"{path}: cannot read ({e.strerror})") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise UnreadableFile(f"{path}: not a regular file (a FIFO, a device or a folder); expected a file")
        chunks, size = [], 0
        while size <= limit:
            chunk = os.read(fd, min(MB, limit + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
        if size > limit:
            raise UnreadableFile(f"{path}: over {limit // MB} MB, more than such a file ever holds")
        return b"".join(chunks)
    finally:
        os.close(fd)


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


def read_json(path: Path, limit: int = JSON_LIMIT) -> Any | None:
    """The JSON at path, or None when it is absent, unreadable, not a regular file or over `limit`
    (treated as not done)."""
    try:
        return json.loads(read_bounded(path, limit).decode("utf-8"))
    except (OSError, ValueError):  # UnreadableFile and UnicodeDecodeError are ValueErrors
        return None
