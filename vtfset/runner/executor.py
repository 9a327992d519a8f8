"""What an executor is: the contract between the run loop (runner/run.py) and the machines that run
its tasks. LocalExecutor (runner/local.py) and RayExecutor (runner/ray.py) implement it.

    with executor:                                 # start pools / connect; always left cleanly
        print(executor.describe())                 # "4 worker(s)", "Ray cluster of 3 node(s), ..."
        executor.run(tasks, on_outcome, streaming=executor.streams)

An executor decides each task's Budget (threads, GPU) from the task's declared `stage.resources` and
what it has, runs `run_task(task, budget)` (runner/execute.py) somewhere, and calls `on_outcome` with
each Outcome in the calling thread. On Ctrl-C it stops what is in flight and raises Interrupted; the
items that finished are kept and a rerun resumes from them.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Callable, Iterable

from .execute import Outcome, Task


class Interrupted(Exception):
    """Ctrl-C: the run stopped; finished items are kept and a rerun resumes from them."""


OnOutcome = Callable[[Outcome], Iterable[Task] | None]


class Executor(ABC):
    name: str = ""
    # True: run() also runs the tasks `on_outcome` returns, so consecutive per-video and per-clip stages
    # overlap (runner/run.py). False: it is handed one stage's tasks per call and what on_outcome
    # returns is ignored.
    streams: bool = False

    @property
    @abstractmethod
    def workers(self) -> int:
        """How many one-CPU tasks can run at once."""

    def describe(self) -> str:
        """Where the tasks run, for the run's start-up line."""
        return f"{self.workers} worker(s)"

    @abstractmethod
    def run(self, tasks: Iterable[Task], on_outcome: OnOutcome, streaming: bool = False) -> None:
        """Run `tasks`, calling `on_outcome` for each; `streaming`: more tasks will come (from
        on_outcome) than are given, so plan for the whole machine rather than for len(tasks)."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc) -> None:
        """Release what the executor holds (processes, a cluster session)."""
