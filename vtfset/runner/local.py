"""The local executor: items of a stage spread over a pool of worker processes on this machine."""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Callable, Iterable

from .execute import Outcome, Task, run_task
from .stage import Budget


class Interrupted(Exception):
    """Ctrl-C: the run stopped; finished items are kept and a rerun resumes from them."""


def _worker_init() -> None:
    # The parent handles Ctrl-C for everyone; a worker must not die mid-publish on the same SIGINT.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # If the runner is killed (even by SIGKILL) its workers go too, so no orphan keeps writing into a
    # workspace that the next run has taken over.
    try:
        PR_SET_PDEATHSIG = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except OSError:
        pass


def cores() -> int:
    """The CPU cores this process may run on (its affinity, which containers and taskset narrow)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def default_workers() -> int:
    return cores()


class LocalExecutor:
    """Runs tasks in-process when workers == 1 (easy to debug), else in a spawned process pool.

    Spawned, not forked: stages use onnxruntime and torch, whose thread pools do not survive fork.
    """

    name = "local"

    def __init__(self, workers: int = 0):
        self.workers = workers or default_workers()
        self._pool: ProcessPoolExecutor | None = None

    def budget(self, task: Task) -> Budget:
        """The cores divided among the workers, so the stages' own thread pools (onnxruntime,
        OpenCV, FFmpeg) use them without oversubscription; never more than the stage can use well
        unless it is alone."""
        share = max(1, cores() // self.workers)
        return Budget(threads=share if self.workers == 1 else min(share, max(1, task.stage.resources.threads)))

    def __enter__(self) -> "LocalExecutor":
        return self

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def run(self, tasks: Iterable[Task], on_outcome: Callable[[Outcome], None]) -> None:
        tasks = list(tasks)
        if self.workers == 1:
            for task in tasks:
                try:
                    on_outcome(run_task(task, self.budget(task)))
                except KeyboardInterrupt:
                    raise Interrupted() from None
            return
        if self._pool is None:
            self._pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_worker_init)
        pending: set[Future] = set()
        queue = iter(tasks)
        try:
            # Keep at most 2 tasks per worker queued, so Ctrl-C has little to cancel.
            for task in queue:
                pending.add(self._pool.submit(run_task, task, self.budget(task)))
                if len(pending) >= 2 * self.workers:
                    break
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    on_outcome(fut.result())
                    nxt = next(queue, None)
                    if nxt is not None:
                        pending.add(self._pool.submit(run_task, nxt, self.budget(nxt)))
        except KeyboardInterrupt:
            self._stop(pending, on_outcome)
            raise Interrupted() from None

    def _stop(self, pending: set[Future], on_outcome: Callable[[Outcome], None]) -> None:
        """First Ctrl-C: let running items finish (their work is kept). A second: abandon them."""
        for fut in pending:
            fut.cancel()
        running = {f for f in pending if not f.cancelled()}
        if running:
            print(f"stopping: waiting for {len(running)} running item(s); Ctrl-C again to abandon them",
                  flush=True)
        try:
            for fut in running:
                try:
                    on_outcome(fut.result())
                except Exception:  # noqa: BLE001 - a worker lost while stopping is simply not done
                    pass
        except KeyboardInterrupt:
            # ProcessPoolExecutor has no public way to kill its workers; their temporary folders are
            # wiped by the next run, and nothing half-written was ever published.
            for proc in list(getattr(self._pool, "_processes", {}).values()):
                proc.kill()
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._pool = None
