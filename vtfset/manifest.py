"""The input manifest: one row per downloaded video (schema in manifests/README.md).

Validation reads the whole file and collects every problem with its line number before anything is
written, so a user fixes a manifest in one pass instead of one error per run.
"""

from __future__ import annotations

import csv
import json
import math
import re
from dataclasses import asdict
from pathlib import Path

from .atomic import MANIFEST_LIMIT, UnreadableFile, read_bounded
from .settings import section

REQUIRED = ("video_id", "path", "subject_id")
OPTIONAL = ("start", "end", "split", "source_url", "license")
SPLITS = ("train", "val", "test")
TIMES = ("start", "end")

# Ids become file names and WebDataset keys; WebDataset splits keys at the first dot, so no dots.
SAFE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,127}$")
SAFE_ID_TEXT = "1-128 letters, digits, '_' or '-', starting with a letter or digit (no dots, slashes or spaces)"


def clip_id(video_id: str, number: int) -> str:
    """A clip's id, which is also its shard key: the video's id and the clip's number, from 000."""
    return f"{video_id}-{number:03d}"


def is_clip_id(key: str, video_id: str) -> bool:
    return re.fullmatch(re.escape(video_id) + r"-\d{3,}", key) is not None


@section
class Video:
    """One manifest row, with `path` resolved to an absolute path: typed like a config section
    (pydantic checks each field), so a workspace's stored rows are checked again when read."""

    video_id: str
    path: str
    subject_id: str
    start: float | None = None
    end: float | None = None
    split: str | None = None
    source_url: str | None = None
    license: str | None = None

    def to_dict(self) -> dict:
        return asdict(self)


class ManifestError(ValueError):
    """Every bad row of a manifest, each as 'file:line: problem'."""

    def __init__(self, path: Path, problems: list[str]):
        self.path, self.problems = path, problems
        super().__init__(f"{path}: {len(problems)} problem(s)\n" + "\n".join(problems))


def _rows(path: Path) -> tuple[list[tuple[int, dict]], list[str]]:
    """(line number, raw row) pairs, plus problems found while reading the file's structure."""
    problems: list[str] = []
    rows: list[tuple[int, dict]] = []
    text = read_bounded(path, MANIFEST_LIMIT).decode("utf-8-sig")
    known = set(REQUIRED) | set(OPTIONAL)
    if path.suffix.lower() in (".jsonl", ".ndjson"):
        for lineno, line in enumerate(text.splitlines(), 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as e:
                problems.append(f"{path}:{lineno}: not valid JSON ({e.msg})")
                continue
            if not isinstance(row, dict):
                problems.append(f"{path}:{lineno}: expected a JSON object, got {type(row).__name__}")
                continue
            for key in sorted(set(row) - known):
                problems.append(f"{path}:{lineno}: unknown key {key!r}, expected {', '.join(REQUIRED + OPTIONAL)}")
            row = {k: v for k, v in row.items() if v is not None}  # null means absent
            for key, value in sorted(row.items()):
                if key in TIMES:
                    continue
                if key in known and not isinstance(value, str):
                    problems.append(f"{path}:{lineno}: {key} is {json.dumps(value)} ({type(value).__name__}), "
                                    "expected a string")
            rows.append((lineno, {k: v for k, v in row.items() if k in TIMES or isinstance(v, str)}))
        return rows, problems
    reader = csv.DictReader(text.splitlines())
    header = reader.fieldnames or []
    for col in sorted({c for c in header if header.count(c) > 1}):
        problems.append(f"{path}:1: column {col!r} appears {header.count(col)} times, expected once")
    for col in header:
        if col not in known:
            problems.append(f"{path}:1: unknown column {col!r}, expected {', '.join(REQUIRED + OPTIONAL)}")
    for col in REQUIRED:
        if col not in header:
            problems.append(f"{path}:1: missing column {col!r}")
    if problems:
        return [], problems
    lineno = 1
    for row in reader:
        lineno = reader.line_num
        if None in row:
            problems.append(f"{path}:{lineno}: {len(row[None])} more field(s) than the header has")
            continue
        rows.append((lineno, {k: v for k, v in row.items() if v not in (None, "")}))
    return rows, problems


def _time(value, key: str, where: str, problems: list[str]) -> float | None:
    if value is None or value == "":
        return None
    if isinstance(value, bool):
        problems.append(f"{where}: {key} is {json.dumps(value)}, expected seconds as a number")
        return None
    try:
        t = float(value)
    except (TypeError, ValueError):
        problems.append(f"{where}: {key} is {value!r}, expected seconds as a number")
        return None
    if not math.isfinite(t) or t < 0:
        problems.append(f"{where}: {key} is {value!r}, expected a finite number of seconds >= 0")
        return None
    return t


def load_manifest(path: str | Path, check_files: bool = True) -> list[Video]:
    """Parse and validate a CSV or JSONL manifest; raise ManifestError listing every bad row."""
    path = Path(path).resolve()
    try:
        rows, problems = _rows(path)
    except UnreadableFile as e:
        raise ManifestError(path, [str(e)]) from None
    except (OSError, UnicodeDecodeError) as e:
        raise ManifestError(path, [f"{path}: cannot read the manifest ({e})"]) from None
    videos: list[Video] = []
    seen: dict[str, int] = {}
    for lineno, row in rows:
        where = f"{path}:{lineno}"
        n_before = len(problems)
        values = {k: (str(v).strip() if k not in ("start", "end") else v) for k, v in row.items()}
        for key in REQUIRED:
            if not values.get(key):
                problems.append(f"{where}: missing {key}")
        vid = values.get("video_id", "")
        if vid and not SAFE_ID.match(vid):
            problems.append(f"{where}: video_id {vid!r} is unsafe as a file name, expected {SAFE_ID_TEXT}")
        elif vid in seen:
            problems.append(f"{where}: duplicate video_id {vid!r} (first on line {seen[vid]})")
        elif vid:
            seen[vid] = lineno
        subject = values.get("subject_id", "")
        if subject and not SAFE_ID.match(subject):
            problems.append(f"{where}: subject_id {subject!r} is unsafe as a file name, expected {SAFE_ID_TEXT}")
        file = None
        if values.get("path"):
            file = Path(values["path"])
            if not file.is_absolute():
                file = path.parent / file
            try:
                missing = check_files and not file.is_file()
            except OSError as e:  # a name the file system cannot hold (ENAMETOOLONG), ...
                problems.append(f"{where}: path {values['path'][:80]!r}...: {e.strerror}")
                file, missing = None, False
            if missing:
                problems.append(f"{where}: file not found: {file}")
        start = _time(values.get("start"), "start", where, problems)
        end = _time(values.get("end"), "end", where, problems)
        if start is not None and end is not None and end <= start:
            problems.append(f"{where}: end {end} is not after start {start}")
        split = values.get("split") or None
        if split is not None and split not in SPLITS:
            problems.append(f"{where}: unknown split {split!r}, expected one of {', '.join(SPLITS)}")
        if len(problems) == n_before:
            videos.append(Video(video_id=vid, path=str(file), subject_id=values["subject_id"], start=start,
                                end=end, split=split, source_url=values.get("source_url") or None,
                                license=values.get("license") or None))
    if not rows and not problems:
        problems.append(f"{path}: the manifest has no rows")
    if problems:
        raise ManifestError(path, problems)
    return videos


def write_manifest_csv(path: str | Path, videos: list[Video]) -> None:
    """Write rows in the manifest schema (used by the demo and the synthetic corpus)."""
    cols = REQUIRED + OPTIONAL
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for v in videos:
            w.writerow({k: ("" if getattr(v, k) is None else getattr(v, k)) for k in cols})
