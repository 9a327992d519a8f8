"""The local executor: items of a stage spread over a pool of worker processes on this machine.

A worker that dies (SIGKILL, the OOM killer, a native crash in a library) breaks the whole process
pool, and every item then in flight is lost with it. Those items are run again one at a time, each
in a process of its own, so that a death is pinned on the item that caused it: that item is recorded
as failed with reason `worker_died` and the signal, after it killed its worker twice, and the run goes
on with a fresh pool.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal
from collections import deque
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Callable, Iterable, Iterator

from .execute import Outcome, Task, record_failure, run_task
from .executor import Executor, Interrupted, OnOutcome
from .stage import Budget

DEATHS_BEFORE_GIVING_UP = 2  # an item that killed its worker this often is not tried again in the run
QUEUED_PER_WORKER = 2  # tasks submitted ahead per worker: enough to keep it busy, little for Ctrl-C to cancel


def cores() -> int:
    """The CPU cores this process may run on (its affinity, which containers and taskset narrow)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def default_workers() -> int:
    return cores()


@contextlib.contextmanager
def _sigint_blocked() -> Iterator[None]:
    """Spawned workers inherit the signal mask: with SIGINT blocked while they start, a Ctrl-C during
    start-up cannot kill one mid-import with a traceback; it reaches the runner when unblocked."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _worker_init() -> None:
    # The parent handles Ctrl-C for everyone; a worker must not die mid-publish on the same SIGINT.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    # If the runner is killed (even by SIGKILL) its workers go too, so no orphan keeps writing into a
    # workspace that the next run has taken over.
    try:
        PR_SET_PDEATHSIG = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except OSError:
        pass


def _run_alone(task: Task, budget: Budget, conn) -> None:
    _worker_init()
    conn.send(run_task(task, budget))
    conn.close()


def _signal_name(exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        try:
            return signal.Signals(-exitcode).name
        except ValueError:
            return f"signal {-exitcode}"
    return f"exit code {exitcode}"


class LocalExecutor(Executor):
    """Runs tasks in-process when workers == 1 (easy to debug), else in a spawned process pool.

    Spawned, not forked: stages use onnxruntime and torch, whose thread pools do not survive fork.
    """

    name = "local"
    streams = True  # run() takes the tasks that on_outcome returns: stages overlap (runner/run.py)

    def __init__(self, workers: int = 0):
        self._workers = workers or default_workers()
        self._pool: ProcessPoolExecutor | None = None
        self._pool_size = 0
        self._context = multiprocessing.get_context("spawn")

    @property
    def workers(self) -> int:
        return self._workers

    def __exit__(self, *exc) -> None:
        self._discard_pool(wait=True)

    def budget(self, task: Task, processes: int | None = None) -> Budget:
        """The cores divided among the processes running at once, so the stages' own thread pools
        (onnxruntime, OpenCV, FFmpeg) use them without oversubscription; never more than the stage
        can use well unless it runs alone."""
        processes = processes or self._pool_size or 1
        share = max(1, cores() // processes)
        return Budget(threads=share if processes == 1 else min(share, max(1, task.stage.resources.threads)))

    def run(self, tasks: Iterable[Task], on_outcome: OnOutcome, streaming: bool = False) -> None:
        """Run the tasks and every task that on_outcome returns for an outcome (the items a finished
        item made ready), those first, so a clip goes on through the stages while others wait.
        `streaming`: more tasks will come than are given, so the pool takes every worker."""
        queue: deque[Task] = deque(tasks)

        def report(outcome: Outcome) -> None:
            queue.extendleft(reversed(list(on_outcome(outcome) or ())))

        if self.workers == 1:
            self._run_serially(queue, report)
            return
        deaths: dict[str, int] = {}
        while queue:
            suspects = self._run_pooled(queue, report, streaming)
            while suspects:
                task = suspects.popleft()
                outcome, exitcode = self._run_isolated(task)
                if outcome is not None:
                    report(outcome)
                    continue
                deaths[task.item.id] = deaths.get(task.item.id, 0) + 1
                if deaths[task.item.id] < DEATHS_BEFORE_GIVING_UP:
                    suspects.append(task)
                    continue
                report(record_failure(task, "worker_died", "WorkerDied",
                                      f"the worker process running this item died ({_signal_name(exitcode)}) "
                                      f"{deaths[task.item.id]} times: a native crash or the memory limit"))

    # -- one process ------------------------------------------------------------------------------
    def _run_serially(self, queue: deque[Task], on_outcome: Callable[[Outcome], None]) -> None:
        """In-process. The first Ctrl-C lets the running item finish, then stops; a second abandons it."""
        stopping = False

        def first_ctrl_c(signum, frame) -> None:
            nonlocal stopping
            if stopping:
                raise KeyboardInterrupt
            stopping = True
            print("stopping after the running item; Ctrl-C again to abandon it", flush=True)

        previous = signal.signal(signal.SIGINT, first_ctrl_c)
        try:
            while queue:
                if stopping:
                    raise Interrupted()
                task = queue.popleft()
                on_outcome(run_task(task, self.budget(task, processes=1)))
            if stopping:
                raise Interrupted()
        except KeyboardInterrupt:
            raise Interrupted() from None
        finally:
            signal.signal(signal.SIGINT, previous)

    # -- a pool -----------------------------------------------------------------------------------
    def _ensure_pool(self, tasks: int) -> ProcessPoolExecutor:
        """A pool of min(workers, tasks) processes: never more processes than there is work for."""
        size = max(1, min(self.workers, tasks))
        if self._pool is not None and self._pool_size >= size:
            return self._pool
        self._discard_pool(wait=True)
        self._pool = ProcessPoolExecutor(size, mp_context=self._context, initializer=_worker_init)
        self._pool_size = size
        return self._pool

    def _discard_pool(self, wait: bool = False) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=wait, cancel_futures=True)
            self._pool, self._pool_size = None, 0

    def _run_pooled(self, queue: deque[Task], on_outcome: Callable[[Outcome], None],
                    streaming: bool) -> deque[Task]:
        """Run the queue's tasks on the pool (on_outcome may add more to it); returns the tasks lost
        with a worker that died (to be run alone)."""
        suspects: deque[Task] = deque()
        while queue:
            # While stages stream, the queue is no measure of the work to come: use every worker.
            pool = self._ensure_pool(self.workers if streaming else len(queue))
            in_flight: dict[Future, Task] = {}
            broken = False
            try:
                while (queue and not broken) or in_flight:
                    while queue and not broken and len(in_flight) < QUEUED_PER_WORKER * self._pool_size:
                        task = queue.popleft()
                        try:
                            with _sigint_blocked():
                                in_flight[pool.submit(run_task, task, self.budget(task))] = task
                        except BrokenProcessPool:
                            queue.appendleft(task)
                            broken = True
                    if not in_flight:
                        break
                    done, _ = wait(in_flight, return_when=FIRST_COMPLETED)
                    for fut in done:
                        task = in_flight.pop(fut)
                        try:
                            on_outcome(fut.result())
                        except BrokenProcessPool:
                            suspects.append(task)
                            broken = True
                    if broken:
                        # Every item still in flight went down with the pool; which one killed it is
                        # not known, so each reruns alone.
                        suspects.extend(in_flight.values())
                        in_flight.clear()
            except KeyboardInterrupt:
                self._stop(in_flight, on_outcome)
                raise Interrupted() from None
            if broken:
                self._discard_pool()
        return suspects

    def _run_isolated(self, task: Task) -> tuple[Outcome | None, int | None]:
        """Run one task in a process of its own: its Outcome, or None and the exit code if it died."""
        receive, send = self._context.Pipe(duplex=False)
        with _sigint_blocked():
            proc = self._context.Process(target=_run_alone, args=(task, self.budget(task, processes=1), send))
            proc.start()
        send.close()
        try:
            outcome = receive.recv()
        except EOFError:
            outcome = None
        except KeyboardInterrupt:
            proc.kill()
            proc.join()
            raise Interrupted() from None
        proc.join()
        return outcome, proc.exitcode

    def _stop(self, in_flight: dict[Future, Task], on_outcome: Callable[[Outcome], None]) -> None:
        """First Ctrl-C: let running items finish (their work is kept). A second: abandon them."""
        for fut in in_flight:
            fut.cancel()
        running = {f for f in in_flight if not f.cancelled()}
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
        self._discard_pool()
