"""Running one item, wherever it runs: a temporary folder, the stage call, the atomic publish, the
record, and a failure record when it goes wrong. Executors only decide where this function runs."""

from __future__ import annotations

import shutil
import time
import traceback
import uuid
from dataclasses import dataclass
from pathlib import Path

from ..atomic import atomic_write_json
from ..workspace import RECORD, Workspace
from .stage import Budget, ConfigView, Item, ItemError, Stage, flag_problem, result_problem


@dataclass(frozen=True)
class Task:
    workspace: str
    stage: Stage
    item: Item
    inputs: dict  # upstream name -> Result, or {upstream item id: Result} for a group item
    config: ConfigView
    fingerprint: str
    run_id: str
    retries: int = 0


@dataclass(frozen=True)
class Outcome:
    stage: str
    item: str
    ok: bool
    seconds: float
    reason: str = ""
    message: str = ""
    started: float = 0.0  # wall-clock time the (last) attempt started
    frames: int | None = None  # the result's "frames", for the stage's frames/s


def run_task(task: Task, budget: Budget) -> Outcome:
    """Run one item with the threads (and GPU) its executor gives it."""
    ws = Workspace(task.workspace)
    stage, item = task.stage, task.item
    attempts = 1 + task.retries
    for attempt in range(1, attempts + 1):
        t0 = time.time()
        ws.log_event(run=task.run_id, stage=stage.name, item=item.id, event="start", attempt=attempt)
        tmp = ws.tmp_dir(stage.name) / f"{item.id}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir(parents=True)
        try:
            result = stage.run(item, task.inputs, task.config, tmp, budget)
        except ItemError as e:
            # Recognised bad input fails the same way every time: no retry.
            return _fail(ws, task, t0, attempt, e.reason, type(e).__name__, str(e), tmp)
        except Exception as e:  # noqa: BLE001 - one item's bug must not stop the others
            if attempt < attempts:
                _remove(tmp)
                continue
            return _fail(ws, task, t0, attempt, type(e).__name__, type(e).__name__, str(e), tmp,
                         tb=traceback.format_exc(limit=8))
        problem = (_undeclared(stage, tmp) or result_problem(stage, result or {})
                   or flag_problem(stage, result or {}, task.inputs))
        if problem:
            return _fail(ws, task, t0, attempt, "output_contract", "OutputContract", problem, tmp)
        seconds = time.time() - t0
        record = {
            "stage": stage.name, "version": stage.version, "item": item.id, "video_id": item.video.video_id if item.video else None,
            "members": list(item.data.get("members", [])) if item.is_group else None,
            "fingerprint": task.fingerprint, "run": task.run_id, "attempt": attempt,
            "started": t0, "seconds": round(seconds, 4),
            "files": sorted(str(p.relative_to(tmp)) for p in tmp.rglob("*") if p.is_file()),
            "result": result or {},
        }
        atomic_write_json(tmp / RECORD, record)
        ws.publish(stage.name, item.id, tmp)
        ws.log_event(run=task.run_id, stage=stage.name, item=item.id, event="done", attempt=attempt)
        frames = record["result"].get("frames")
        return Outcome(stage.name, item.id, True, seconds, started=t0,
                       frames=frames if isinstance(frames, int) and not isinstance(frames, bool) else None)
    raise AssertionError("unreachable")


def _undeclared(stage: Stage, tmp: Path) -> str:
    """Why the folder breaks the stage's declared outputs, or '' (a stage bug, caught before publish)."""
    declared = {f.name for f in stage.outputs.values()}
    missing = [f.name for f in stage.outputs.values() if f.required and not (tmp / f.name).exists()]
    extra = sorted(p.name for p in tmp.iterdir() if p.name not in declared)
    if missing or extra:
        return (f"stage {stage.name} broke its declared outputs: missing {missing or 'none'}, "
                f"undeclared {extra or 'none'}")
    return ""


def _remove(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)


def record_failure(task: Task, reason: str, error_type: str, message: str) -> Outcome:
    """Record a failure the item could not record itself (its worker process died)."""
    return _write_failure(Workspace(task.workspace), task, 0.0, 0, reason, error_type, message)


def _fail(ws: Workspace, task: Task, t0: float, attempt: int, reason: str, error_type: str, message: str,
          tmp: Path, tb: str | None = None) -> Outcome:
    _remove(tmp)
    return _write_failure(ws, task, time.time() - t0, attempt, reason, error_type, message, tb)


def _write_failure(ws: Workspace, task: Task, seconds: float, attempt: int, reason: str, error_type: str,
                   message: str, tb: str | None = None) -> Outcome:
    atomic_write_json(ws.failure_path(task.stage.name, task.item.id), {
        "stage": task.stage.name, "item": task.item.id,
        "video_id": task.item.video.video_id if task.item.video else None,
        "path": task.item.video.path if task.item.video else None, "fingerprint": task.fingerprint, "run": task.run_id,
        "attempt": attempt, "reason": reason, "error_type": error_type, "message": message,
        "traceback": tb, "time": time.time(),
    })
    ws.log_event(run=task.run_id, stage=task.stage.name, item=task.item.id, event="failed", reason=reason)
    return Outcome(task.stage.name, task.item.id, False, seconds, reason, message, started=time.time() - seconds)
