"""`beside`: one call in a second process, its result or its exception handed back as its own."""

from __future__ import annotations

import os
import sys
import time

import numpy as np
import pytest
import torch
from threadpoolctl import threadpool_info

from vtfset.trainer.background import beside
from vtfset.trainer.errors import TrainerError


def pid_threads_and_sum(values: np.ndarray) -> tuple[int, int, float]:
    return os.getpid(), torch.get_num_threads(), float(torch.as_tensor(values).sum())  # torch in the child


def refuse(key: str) -> None:
    raise TrainerError(f"sample {key}: its motion has 1 non-finite value(s), the first at frame 3")


class TwoPartError(Exception):
    def __init__(self, path: str, why: str):
        super().__init__(f"{path}: {why}")


def refuse_in_two_parts() -> None:
    raise TwoPartError("a.tar", "truncated")  # pickles, but its __init__ cannot be called with its args


def die() -> None:
    os._exit(5)


def write_later(path: str) -> None:
    time.sleep(2)
    with open(path, "w") as f:
        f.write("done")


def blas_threads() -> list[int]:
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]


def test_the_result_comes_from_a_second_process_which_gets_a_core_of_its_own():
    torch.ones(256, 256) @ torch.ones(256, 256)  # the parent's thread pool has run before the fork
    threads, blas = torch.get_num_threads(), blas_threads()
    with beside(pid_threads_and_sum, np.arange(10.0)) as result:
        assert torch.get_num_threads() == max(1, threads - 1)
        assert blas_threads() == [max(1, n - 1) for n in blas]
        pid, child_threads, total = result()
        assert torch.get_num_threads() == threads and blas_threads() == blas  # the child is done
    assert total == 45.0 and pid != os.getpid() and child_threads == 1
    assert torch.get_num_threads() == threads and blas_threads() == blas


def test_the_childs_exception_is_raised_here_with_its_type_and_message():
    with beside(refuse, "s001-u01") as result:
        with pytest.raises(TrainerError, match=r"^sample s001-u01: its motion has 1 non-finite value\(s\)"):
            result()


def test_an_exception_that_does_not_survive_pickling_still_says_what_it_was():
    with beside(refuse_in_two_parts) as result:
        with pytest.raises(RuntimeError, match=r"refuse_in_two_parts: TwoPartError: a.tar: truncated"):
            result()


def test_a_child_that_dies_is_an_error_with_its_exit_code():
    with beside(die) as result:
        with pytest.raises(RuntimeError, match=r"die ended without a result \(exit code 5\)"):
            result()


def test_leaving_before_the_result_stops_the_child(tmp_path):
    marker = tmp_path / "written"
    threads = torch.get_num_threads()
    with pytest.raises(RuntimeError, match="the caller's own error"):
        with beside(write_later, str(marker)):
            raise RuntimeError("the caller's own error")
    assert torch.get_num_threads() == threads
    time.sleep(3)
    assert not marker.exists()


def test_off_linux_the_call_runs_here_when_asked(monkeypatch):
    monkeypatch.setattr(sys, "platform", "darwin")
    with beside(pid_threads_and_sum, np.arange(4.0)) as result:
        assert result() == (os.getpid(), torch.get_num_threads(), 6.0)
