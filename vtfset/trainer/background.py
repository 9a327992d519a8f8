"""One call run in a second process while this one goes on: `vtfset eval` reads the training
split for its nearest-neighbour baseline beside the model's predictions.

    with beside(read_index, "shards/") as index:
        ...                      # this process's own work
        nearest = index()        # waits for the child's result, or raises its exception
"""

from __future__ import annotations

import contextlib
import multiprocessing
from collections.abc import Callable, Iterator
from typing import TypeVar

import torch
from threadpoolctl import threadpool_limits

T = TypeVar("T")


@contextlib.contextmanager
def beside(function: Callable[..., T], *args) -> Iterator[Callable[[], T]]:
    """Start function(*args) in a second process; gives a function that waits for its result and
    returns it, or raises the exception it raised. Where processes cannot fork, or in a daemon
    process (a pool's worker, which may not start one), the call runs when its result is asked for.

    While the child runs, this process leaves it one core: torch and the BLAS run one thread
    fewer (at least one), the child one thread. On 2 cores two threads each on both sides fought
    over the cores, and the parent's predictions took twice as long.

    Forked, not spawned (a spawned child would first import torch, the time it is meant to save)
    and not through a process pool, which would pickle the arguments (in-memory samples) to send
    them. The child sets its thread pools to one thread before any work, as torch's DataLoader
    workers do: the parent's OpenMP threads are not in the fork. Leaving the block before the
    result was asked for (an error) stops the child."""
    if "fork" not in multiprocessing.get_all_start_methods() or multiprocessing.current_process().daemon:
        yield lambda: function(*args)
        return
    context = multiprocessing.get_context("fork")
    receive, send = context.Pipe(duplex=False)

    def child() -> None:
        torch.set_num_threads(1)
        threadpool_limits(1)
        try:
            outcome = (True, function(*args))
        except Exception as e:  # noqa: BLE001 - every failure goes back to the parent, to be raised there
            outcome = (False, e)
        try:
            send.send(outcome)
        except Exception as e:  # noqa: BLE001 - a result or an exception that does not pickle
            send.send((False, RuntimeError(f"{function.__name__}: its outcome could not be sent back ({e})")))

    threads = torch.get_num_threads()
    process = context.Process(target=child, daemon=True)
    process.start()
    send.close()
    with threadpool_limits(max(1, threads - 1), user_api="blas"):
        torch.set_num_threads(max(1, threads - 1))

        def result() -> T:
            try:
                ok, value = receive.recv()
            except EOFError:
                raise RuntimeError(f"the process running {function.__name__} ended without a result "
                                   f"(exit code {process.exitcode})") from None
            finally:
                process.join()
            if not ok:
                raise value
            return value

        try:
            yield result
        finally:
            torch.set_num_threads(threads)
            if process.is_alive():
                process.kill()
                process.join()
            receive.close()
