"""The executors a run can use, each declared once: its name, what it is for, what its options allow
(checked before anything is read or written), and how it is made. A new executor is its class (an
`Executor`, vtfset/runner/executor.py) and one entry in EXECUTORS; the command line's `--executor`
choices, its help and the checks come from here."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from .executor import Executor


class ExecutorOptionError(ValueError):
    """An option the chosen executor cannot take; the message names it and what to do instead."""


@dataclass(frozen=True)
class ExecutorKind:
    name: str
    help: str
    # (workers, address) as given on the command line (None: not given): raises ExecutorOptionError.
    check: Callable[[int | None, str | None], None]
    # (workers, address) -> the executor; workers already defaulted from the recipe.
    make: Callable[[int, str | None], Executor]


def _check_local(workers: int | None, address: str | None) -> None:
    if address is not None:
        raise ExecutorOptionError("--address names a Ray cluster; it needs --executor ray")


def _make_local(workers: int, address: str | None) -> Executor:
    from .local import LocalExecutor

    return LocalExecutor(workers)


def _check_ray(workers: int | None, address: str | None) -> None:
    from .ray import RayMissing, require_ray

    try:
        require_ray()  # Ray is an optional extra, imported only for this executor
    except RayMissing as e:
        raise ExecutorOptionError(str(e)) from None
    if workers is not None:
        raise ExecutorOptionError(f"--workers {workers} sizes the local process pool; under --executor ray the "
                                  "cluster's CPUs and each stage's declared resources decide how many items run "
                                  "at once")


def _make_ray(workers: int, address: str | None) -> Executor:
    from .ray import RayExecutor

    return RayExecutor(address)


EXECUTORS = {kind.name: kind for kind in (
    ExecutorKind("local", "a process pool on this machine (--workers)", _check_local, _make_local),
    ExecutorKind("ray", "a Ray cluster (--address; docs/distributed.md)", _check_ray, _make_ray),
)}


def executor_kind(name: str) -> ExecutorKind:
    if name not in EXECUTORS:
        raise ExecutorOptionError(f"executor {name!r}: expected one of {', '.join(EXECUTORS)}")
    return EXECUTORS[name]
