"""One call run in a second process while this one goes on: `vtfset eval` reads the training
split for its nearest-neighbour baseline beside the model's predictions.

    with beside(load_clips, "shards/", "train", features) as train_clips:
        ...                      # this process's own work
        clips = train_clips()    # waits for the child's result, or raises its exception
"""

from __future__ import annotations

import contextlib
import multiprocessing
import pickle
import signal
import sys
from collections.abc import Callable, Iterator
from typing import TypeVar

import torch
from threadpoolctl import threadpool_info, threadpool_limits

T = TypeVar("T")


@contextlib.contextmanager
def beside(function: Callable[..., T], *args) -> Iterator[Callable[[], T]]:
    """Start function(*args) in a second process; gives a function that waits for its result and
    returns it, or raises the exception it raised (as a RuntimeError naming its type when it does
    not survive pickling). Off Linux, or in a daemon process (a pool's worker, which may not start
    one), the call runs in this process when its result is asked for.

    Until the child has given its result, this process leaves it one core: torch and the BLAS
    run one thread fewer than they had (at least one), the child one thread. On 2 cores, two
    threads each on both sides fought over the cores, and the parent's predictions took twice as
    long.

    Forked, not spawned (a spawned child would first import torch, the time it is meant to save)
    and not through a process pool, which would pickle the arguments (in-memory samples) to send
    them. Fork only on Linux: macOS's system libraries are not safe across a fork. The child sets
    its thread pools to one thread before any work, as torch's DataLoader workers do (the parent's
    OpenMP threads are not in the fork), and must not use CUDA, which cannot be re-initialised in
    a forked process. Leaving the block before the result arrived (an error, an interrupt) kills
    the child; an interrupt is the parent's to handle, so the child ignores SIGINT."""
    if not sys.platform.startswith("linux") or multiprocessing.current_process().daemon:
        yield lambda: function(*args)
        return
    name = getattr(function, "__qualname__", repr(function))
    context = multiprocessing.get_context("fork")
    receive, send = context.Pipe(duplex=False)

    def child() -> None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        torch.set_num_threads(1)
        threadpool_limits(1)
        try:
            outcome = (True, function(*args))
        except Exception as e:  # noqa: BLE001 - every failure goes back to the parent, to be raised there
            outcome = (False, e)
        try:
            message = pickle.dumps(outcome)
            if not outcome[0]:  # an exception whose __init__ takes other arguments fails only in loads
                pickle.loads(message)
        except Exception as e:  # noqa: BLE001 - a result or an exception that does not survive pickling
            what = f"{type(outcome[1]).__name__}: {outcome[1]}" if not outcome[0] else "its result"
            message = pickle.dumps((False, RuntimeError(f"{name}: {what} (could not be sent back: {e})")))
        send.send_bytes(message)

    threads = torch.get_num_threads()
    fewer = {lib["prefix"]: max(1, lib["num_threads"] - 1) for lib in threadpool_info() if lib["user_api"] == "blas"}
    process = None
    try:
        process = context.Process(target=child, daemon=True)
        process.start()
        send.close()
        with threadpool_limits(fewer) as limits:
            torch.set_num_threads(max(1, threads - 1))

            def result() -> T:
                try:
                    ok, value = pickle.loads(receive.recv_bytes())
                except EOFError:
                    ok, value = None, None
                process.join()  # it has sent its outcome, or ended without one
                limits.restore_original_limits()  # its core is free again
                torch.set_num_threads(threads)
                if ok is None:
                    raise RuntimeError(f"the process running {name} ended without a result "
                                       f"(exit code {process.exitcode})")
                if not ok:
                    raise value
                return value

            yield result
    finally:
        torch.set_num_threads(threads)
        if process is not None and process.is_alive():
            process.kill()
            process.join()
        receive.close()
        send.close()
