"""`beside`: one call in a second process, its result or its exception handed back as its own."""

from __future__ import annotations

import multiprocessing
import os
import time

import numpy as np
import pytest
import torch

from vtfset.trainer.background import beside
from vtfset.trainer.errors import TrainerError


def pid_and_sum(values: np.ndarray) -> tuple[int, float]:
    return os.getpid(), float(torch.as_tensor(values).sum())  # a torch operation in the child


def refuse(key: str) -> None:
    raise TrainerError(f"sample {key}: its motion has 1 non-finite value(s), the first at frame 3")


def write_later(path: str) -> None:
    time.sleep(2)
    with open(path, "w") as f:
        f.write("done")


def test_the_result_comes_from_a_second_process_and_the_threads_come_back():
    torch.ones(256, 256) @ torch.ones(256, 256)  # the parent's thread pool has run before the fork
    threads = torch.get_num_threads()
    with beside(pid_and_sum, np.arange(10.0)) as result:
        pid, total = result()
    assert total == 45.0 and pid != os.getpid()
    assert torch.get_num_threads() == threads


def test_the_childs_exception_is_raised_here_with_its_type_and_message():
    with beside(refuse, "s001-u01") as result:
        with pytest.raises(TrainerError, match=r"^sample s001-u01: its motion has 1 non-finite value\(s\)"):
            result()


def test_leaving_before_the_result_stops_the_child(tmp_path):
    marker = tmp_path / "written"
    with pytest.raises(RuntimeError, match="the caller's own error"):
        with beside(write_later, str(marker)):
            raise RuntimeError("the caller's own error")
    time.sleep(3)
    assert not marker.exists()


def test_without_fork_the_call_runs_when_asked(monkeypatch):
    monkeypatch.setattr(multiprocessing, "get_all_start_methods", lambda: ["spawn"])
    with beside(pid_and_sum, np.arange(4.0)) as result:
        assert result() == (os.getpid(), 6.0)
