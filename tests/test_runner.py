"""The runner's promises: fresh results are reused, stale ones rerun, failures stay local, and a
killed run resumes without redoing or half-writing anything."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
import toystages
from processes import as_from_a_shell
from vtfset.config import MediaConfig
from vtfset.recipe import PipelineConfig
from vtfset.runner import Budget, Executor, run_stages
from vtfset.runner.execute import run_task
from vtfset.smoothing import SmoothConfig
from vtfset.workspace import Workspace

TESTS = Path(__file__).parent


def started(ws: Workspace, run: str) -> Counter:
    return Counter(e["stage"] for e in ws.events() if e["run"] == run and e["event"] == "start")


def tree(root: Path) -> dict[str, bytes]:
    """Every output file below the stage folders, except records and stage figures (which carry times
    and run ids)."""
    out = {}
    for stage in ("first", "second", "third", "subject", "dataset"):
        for p in sorted((root / stage).rglob("*")):
            if p.is_file() and p.name not in ("record.json", "_stats.json"):
                out[str(p.relative_to(root))] = p.read_bytes()
    return out


def test_fresh_results_are_reused(tmp_path):
    videos = toystages.make_videos(tmp_path / "in", 3)
    first = toystages.run(tmp_path / "w", videos, workers=1)
    assert {s: c["done"] for s, c in first["stages"].items()} == {"first": 3, "second": 3, "third": 6,
                                                                  "subject": 3, "dataset": 1}
    again = toystages.run(tmp_path / "w", videos, workers=1)
    assert started(Workspace(tmp_path / "w"), again["run"]) == Counter()


def test_config_change_reruns_that_stage_and_later_only(tmp_path):
    videos = toystages.make_videos(tmp_path / "in", 3)
    ws = Workspace(tmp_path / "w")
    base = PipelineConfig()
    toystages.run(ws.root, videos, base, workers=1)

    smoother = dataclasses.replace(base, smooth=SmoothConfig(weights=[0.25, 0.25, 0.25, 0.25]))
    r = toystages.run(ws.root, videos, smoother, workers=1)
    assert started(ws, r["run"]) == Counter({"third": 6, "subject": 3, "dataset": 1})
    assert "weights=[0.25, 0.25, 0.25, 0.25]" in (ws.item_dir("third", "v00-c1") / "third.txt").read_text()

    faster = dataclasses.replace(smoother, media=MediaConfig(fps=25.0))
    r = toystages.run(ws.root, videos, faster, workers=1)
    assert started(ws, r["run"]) == Counter({"second": 3, "third": 6, "subject": 3, "dataset": 1})
    assert "fps=25.0" in (ws.item_dir("third", "v02-c0") / "third.txt").read_text()


def test_edited_input_file_reruns_its_item_only(tmp_path):
    videos = toystages.make_videos(tmp_path / "in", 3)
    ws = Workspace(tmp_path / "w")
    toystages.run(ws.root, videos, workers=1)
    time.sleep(0.01)
    Path(videos[1].path).write_bytes(b"ok, re-downloaded")
    r = toystages.run(ws.root, videos, workers=1)
    items = {(e["stage"], e["item"]) for e in ws.events() if e["run"] == r["run"] and e["event"] == "start"}
    # ... and only the groups that item is in: its subject and the whole dataset.
    assert items == {("first", "v01"), ("second", "v01"), ("third", "v01-c0"), ("third", "v01-c1"),
                     ("subject", "s1"), ("dataset", "dataset")}


def test_failing_item_is_recorded_and_the_rest_finish(tmp_path):
    videos = toystages.make_videos(tmp_path / "in", 4, bad=(2,))
    ws = Workspace(tmp_path / "w")
    r = toystages.run(ws.root, videos, workers=2)
    s = r["stages"]
    assert (s["first"]["done"], s["first"]["failed"]) == (3, 1)
    assert s["first"]["failure_reasons"] == [["bad_input", 1]]
    assert (s["second"]["done"], s["second"]["blocked"]) == (3, 1)
    assert s["second"]["blocked_by"] == [["first", 1]]  # status says what the blocked item waits for
    assert s["third"]["done"] == 6
    failure = ws.failure("first", "v02")
    assert failure["stage"] == "first" and failure["item"] == "v02"
    assert failure["error_type"] == "ItemError" and "toy input marked bad" in failure["message"]
    assert not ws.item_dir("first", "v02").exists()

    # Fixing the input lets the next run finish that item and everything downstream of it.
    Path(videos[2].path).write_bytes(b"ok now")
    r = toystages.run(ws.root, videos, workers=2)
    assert all(c["done"] == c["total"] for c in r["stages"].values())
    assert ws.failure("first", "v02") is None


def test_unexpected_exception_is_recorded_with_its_type(tmp_path):
    videos = toystages.make_videos(tmp_path / "in", 2)
    Path(videos[0].path).unlink()  # the toy stage reads it: FileNotFoundError, not an ItemError
    ws = Workspace(tmp_path / "w")
    r = toystages.run(ws.root, videos, workers=1)
    assert r["stages"]["first"]["done"] == 1
    failure = ws.failure("first", "v00")
    assert failure["error_type"] == "FileNotFoundError" and failure["reason"] == "FileNotFoundError"
    assert "v00.bin" in failure["message"] and failure["traceback"]


def _run_in_subprocess(workdir: Path, inputs: Path, n: int, delay: float, workers: int = 2) -> subprocess.Popen:
    env = dict(os.environ, TOY_DELAY=str(delay), PYTHONPATH=str(TESTS))
    return subprocess.Popen([sys.executable, str(TESTS / "toystages.py"), str(workdir), str(inputs), str(n),
                             str(workers)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            preexec_fn=as_from_a_shell)


def _wait_for_done(ws: Workspace, stage: str, count: int) -> None:
    deadline = time.time() + 60
    while time.time() < deadline:
        if sum(e["event"] == "done" and e["stage"] == stage for e in ws.events()) >= count:
            return
        time.sleep(0.05)
    raise AssertionError(f"{stage} never reached {count} finished items")


@pytest.mark.slow  # a runner subprocess
def test_sigkill_mid_stage_resumes_without_redoing_finished_items(tmp_path):
    n = 10
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    proc = _run_in_subprocess(killed, tmp_path / "in", n, delay=0.25)
    ws = Workspace(killed)
    _wait_for_done(ws, "second", 3)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    time.sleep(0.5)  # workers die with the runner (PDEATHSIG); nothing may write after this
    before = ws.events()
    time.sleep(0.5)
    assert ws.events() == before, "orphan workers kept writing after the runner was killed"
    done_before = {(e["stage"], e["item"]) for e in before if e["event"] == "done"}
    assert 3 <= len([d for d in done_before if d[0] == "second"]) < n, "the kill did not land mid-stage"

    resumed = _run_in_subprocess(killed, tmp_path / "in", n, delay=0.0)
    out, err = resumed.communicate(timeout=120)
    assert resumed.returncode == 0, err.decode()
    second_run = json.loads(out)["run"]
    restarted = {(e["stage"], e["item"]) for e in ws.events() if e["run"] == second_run and e["event"] == "start"}
    assert not restarted & done_before, "a finished item ran again"
    done_all = Counter((e["stage"], e["item"]) for e in ws.events() if e["event"] == "done")
    assert max(done_all.values()) == 1
    # Count published records, not "done" events: a kill between an item's publish and its event
    # leaves the item finished (and rightly not redone) with no "done" line in the log.
    published = {s: len(list(ws.stage_dir(s).glob("*/record.json")))
                 for s in ("first", "second", "third", "subject", "dataset")}
    assert published == {"first": n, "second": n, "third": 2 * n, "subject": 3, "dataset": 1}

    reference = _run_in_subprocess(clean, tmp_path / "in", n, delay=0.0)
    reference.communicate(timeout=120)
    assert tree(killed) == tree(clean)
    assert not any((killed / s / ".tmp").exists() and any((killed / s / ".tmp").iterdir())
                   for s in ("first", "second", "third"))


@pytest.mark.slow  # a runner subprocess
@pytest.mark.parametrize("workers", [1, 2])
def test_ctrl_c_stops_cleanly_and_the_rerun_finishes(tmp_path, workers):
    n = 8
    proc = _run_in_subprocess(tmp_path / "w", tmp_path / "in", n, delay=0.3, workers=workers)
    ws = Workspace(tmp_path / "w")
    _wait_for_done(ws, "first", 2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err.decode()
    assert "Traceback" not in err.decode()
    finished = sorted(p.parent.name for p in ws.stage_dir("first").glob("*/record.json"))
    assert 2 <= len(finished) < n
    assert all(ws.record("first", i)["result"]["clips"] for i in finished)

    resumed = _run_in_subprocess(tmp_path / "w", tmp_path / "in", n, delay=0.0, workers=workers)
    out, err = resumed.communicate(timeout=120)
    assert resumed.returncode == 0, err.decode()
    summary = json.loads(out)["stages"]
    assert [summary[s]["done"] for s in ("first", "second", "third", "subject", "dataset")] == [n, n, 2 * n, 3, 1]
    done = Counter((e["stage"], e["item"]) for e in ws.events() if e["event"] == "done")
    assert max(done.values()) == 1


def test_second_runner_on_a_busy_workspace_is_refused(tmp_path):
    from vtfset.workspace import WorkspaceBusy

    ws = Workspace(tmp_path / "w")
    with ws.lock():
        try:
            with ws.lock():
                raise AssertionError("the second lock was granted")
        except WorkspaceBusy as e:
            assert str(tmp_path / "w") in str(e)


@pytest.mark.parametrize("workers", [1, 2])
def test_stages_overlap_a_clip_goes_on_while_other_videos_wait(tmp_path, workers, monkeypatch):
    """Per-video and per-clip stages stream: a clip's later stages run as soon as its own inputs
    are done, not after the whole earlier stage, so no core idles at a stage's tail. Group stages
    still wait for all their members."""
    monkeypatch.setenv("TOY_DELAY", "0.05")
    # More videos than the pool holds in flight (2 per worker), so later stages can start early.
    videos = toystages.make_videos(tmp_path / "in", 8)
    r = toystages.run(tmp_path / "w", videos, workers=workers)
    assert {s: c["done"] for s, c in r["stages"].items()} == {"first": 8, "second": 8, "third": 16,
                                                              "subject": 3, "dataset": 1}
    events = [e for e in Workspace(tmp_path / "w").events() if e["run"] == r["run"]]
    starts = {(e["stage"], e["item"]): e["t"] for e in events if e["event"] == "start"}
    dones = {(e["stage"], e["item"]): e["t"] for e in events if e["event"] == "done"}
    last_first = max(t for (stage, _), t in dones.items() if stage == "first")
    assert min(t for (stage, _), t in starts.items() if stage == "third") < last_first
    # ... and the group stage starts only after the last clip it groups.
    last_third = max(t for (stage, _), t in dones.items() if stage == "third")
    assert min(t for (stage, _), t in starts.items() if stage == "subject") >= last_third
    if workers == 1:
        # One process goes depth first: a video's clips are finished before the next video starts.
        order = [(e["stage"], e["item"]) for e in events if e["event"] == "start"][:5]
        assert order == [("first", "v00"), ("second", "v00"), ("third", "v00-c0"), ("third", "v00-c1"),
                         ("first", "v01")]


class OneAtATime(Executor):
    """The smallest executor the contract allows: `workers` and `run`, no streaming."""
    name = "one-at-a-time"

    def __init__(self):
        self.calls: list[set[str]] = []

    @property
    def workers(self) -> int:
        return 1

    def run(self, tasks, on_outcome, streaming=False):
        assert not streaming  # streams is False: the run loop hands it one stage at a time
        tasks = list(tasks)
        self.calls.append({t.stage.name for t in tasks})
        for task in tasks:
            assert on_outcome(run_task(task, Budget(threads=1))) in (None, [])


def test_an_executor_that_implements_the_base_class_runs_a_recipe_to_the_same_bytes(tmp_path):
    videos = toystages.make_videos(tmp_path / "in", 3)
    toystages.run(tmp_path / "local", videos, workers=2)
    ex = OneAtATime()
    ws = Workspace(tmp_path / "mine")
    with ws.lock(), ex:
        summary = run_stages(toystages.STAGES, PipelineConfig(), videos, ws, ex)
    assert {s: c["done"] for s, c in summary["stages"].items()} == {"first": 3, "second": 3, "third": 6,
                                                                    "subject": 3, "dataset": 1}
    assert [c for c in ex.calls if c] == [{"first"}, {"second"}, {"third"}, {"subject"}, {"dataset"}]
    assert ex.describe() == "1 worker(s)"
    assert tree(tmp_path / "mine") == tree(tmp_path / "local")
    with pytest.raises(TypeError):  # an executor without run() is refused when it is made, not mid-run
        type("NoRun", (Executor,), {"workers": 1})()


def test_the_overall_line_estimates_streamed_items_and_the_time_left():
    """Two videos, their clips streaming into a per-clip stage: after one video gave 3 clips, the
    per-clip stage expects 3 more; the ETA is the work left at each stage's pace over the workers."""
    import io

    from vtfset.runner.execute import Outcome
    from vtfset.runner.progress import RunProgress

    out = io.StringIO()
    progress = RunProgress({"probe": (2, 0), "crop": (0, 0)}, out, upstream={"crop": ["probe"]}, workers=2)
    progress.PLAIN_EVERY_S = 0.0
    assert progress.overall()["eta_s"] is None  # nothing has finished: no pace to go by
    progress.update(Outcome("probe", "v1", True, seconds=1.0))
    for clip in ("a", "b", "c"):
        progress.grow("crop")
    assert progress.estimated_total("crop") == 6
    progress.update(Outcome("crop", "v1-a", True, seconds=4.0, frames=100))
    o = progress.overall()
    assert (o["done"], o["planned"], o["frames"], o["frames_planned"]) == (2, 8, 100, 600)
    assert o["eta_s"] == pytest.approx((1 * 1.0 + 5 * 4.0) / 2)
    progress.update(Outcome("probe", "v2", False, seconds=1.0, reason="undecodable", message="v2.mp4: bad"))
    assert progress.estimated_total("crop") == 3  # the failed video brings no clips
    for clip in ("v1-b", "v1-c"):
        progress.update(Outcome("crop", clip, True, seconds=4.0, frames=100))
    assert progress.overall()["eta_s"] == 0
    lines = [line for line in out.getvalue().splitlines() if line.startswith("[overall]")]
    assert lines[-1].startswith("[overall] 5/5 items, 300/300 frames") and lines[-1].endswith("eta 0s")


def test_a_stage_rate_is_its_frames_over_its_own_busy_seconds_not_the_runs():
    """Two stages streaming through one 10 s run: each spans the run, but the quick one was busy for
    2 s of it and the slow one for 8, so their rates differ by the work, not by the run."""
    from vtfset.runner.execute import Outcome
    from vtfset.runner.stats import stage_stats

    def items(stage, spans, frames):
        return [Outcome(stage, f"c{i}", True, b - a, started=a, frames=frames) for i, (a, b) in enumerate(spans)]

    quick = stage_stats("r", items("quick", [(0.0, 1.0), (9.0, 10.0)], 30), 0.0, 10.0)
    slow = stage_stats("r", items("slow", [(0.5, 4.5), (4.5, 8.5)], 30), 0.0, 10.0)
    assert quick["wall_s"] == 10.0 and quick["busy_s"] == 2.0 and quick["frames_per_s"] == 30.0
    assert slow["busy_s"] == 8.0 and slow["frames_per_s"] == 7.5 and slow["run_wall_s"] == 10.0
    # Two items at once: the stage's rate counts both workers, the per-worker rate one.
    pair = stage_stats("r", items("pair", [(0.0, 2.0), (0.0, 2.0)], 30), 0.0, 4.0)
    assert pair["frames_per_s"] == 30.0 and pair["frames_per_worker_s"] == 15.0 and pair["workers_mean"] == 2.0
    assert pair["busy_share"] == 0.5


def test_a_new_executor_is_its_class_and_one_registry_entry(tmp_path, monkeypatch):
    """As docs/architecture.md says: the run command's choices, its option checks and the run itself
    come from vtfset/runner/executors.py's EXECUTORS."""
    from vtfset.cli import build_parser
    from vtfset.runner.executors import EXECUTORS, ExecutorKind, ExecutorOptionError, executor_kind
    from vtfset.runner.session import run_recipe

    def check(workers, address):
        if address is not None:
            raise ExecutorOptionError("--address: the one-at-a-time executor has no cluster")

    monkeypatch.setitem(EXECUTORS, "one", ExecutorKind("one", "one item at a time", check,
                                                       lambda workers, address: OneAtATime()))
    run = build_parser().parse_args(["run", "--workdir", str(tmp_path / "w"), "--executor", "one"])
    assert run.executor == "one"
    with pytest.raises(ExecutorOptionError, match="no cluster"):
        executor_kind("one").check(None, "host:6379")
    with pytest.raises(ExecutorOptionError, match="expected one of local, ray, one"):
        executor_kind("slurm")
    videos = toystages.make_videos(tmp_path / "in", 2)
    summary = run_recipe(toystages.STAGES, PipelineConfig(), videos, tmp_path / "mine", executor="one")
    assert summary["stages"]["dataset"]["done"] == 1


def test_a_tampered_stats_file_counts_as_not_recorded(tmp_path):
    """`status --json` passed a tampered `_stats.json` through verbatim (26 MB in, 56 MB out; issue
    44): what the runner did not write is read as no figures."""
    from vtfset.runner import last_run_stats
    from vtfset.workspace import STATS

    videos = toystages.make_videos(tmp_path / "in", 3)
    ws = Workspace(tmp_path / "w")
    toystages.run(ws.root, videos, workers=1)
    written = last_run_stats(ws, "first")
    assert written["items"] == 3 and written["item_s"]["max"] >= written["item_s"]["median"]
    for tampered in ({**written, "extra": "x" * 100}, {**written, "items": "3"}, ["not", "an", "object"]):
        (ws.stage_dir("first") / STATS).write_text(json.dumps(tampered))
        assert last_run_stats(ws, "first") is None
    (ws.stage_dir("first") / STATS).write_text(json.dumps({**written, "run": "x" * 100_000}))  # over the size cap
    assert last_run_stats(ws, "first") is None
