"""The Ray executor: the same tasks as the local executor, run on a Ray cluster.

Nothing about a stage changes: each task still runs `execute.run_task(task, budget)`, which makes the
temporary folder, calls the stage, publishes atomically and writes the record or the failure record,
on whichever node Ray picked. This module only decides where that call runs and with what:

- a per-item or aggregate stage's item is a Ray task asking for the stage's declared
  `Resources.threads` CPUs (capped by the largest node) and `memory_mb` of memory;
- a stage whose items want a GPU (`Resources.gpu`, the encoder) runs on a pool of actors, one
  onnxruntime session each (the stage caches its session per process, and an actor is one long-lived
  process), each actor asking for one GPU when the cluster has GPUs and for CPUs otherwise;
- the workspace must be one shared folder that every node sees at the same path: before a stage's
  items are scheduled, a probe task on every alive node reads a file the driver wrote there and writes,
  reads and deletes one of its own, and the run is refused naming each node that cannot.

A worker process killed mid-item (the OOM killer, a lost node, SIGKILL) is retried by Ray; the retry
redoes the item in a fresh temporary folder, and nothing of the lost attempt was published. If the
lost attempt had already published before it died, the retry sees this run's record with this
fingerprint and reports the item done instead of doing it twice. An item whose worker died on every
attempt is recorded as failed (`worker_died`), as the local executor records it.
"""

from __future__ import annotations

import logging
import socket
import uuid
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

from ..workspace import Workspace
from .execute import Outcome, Task, record_failure, run_task
from .executor import Executor, Interrupted
from .stage import Budget, StageRefused

RETRIES = 3  # extra attempts after a worker or node died mid-item: clusters lose nodes (spot VMs, OOM)
QUEUED_PER_SLOT = 2  # tasks in flight per slot that can run at once: busy workers, little to cancel on Ctrl-C
PROBE_TIMEOUT_S = 120.0  # a node that cannot start a probe task in this long is named as unusable
PROBE_DIR = ".tmp"  # under the workspace root; the probe folder is removed again at once
INSTALL = "pip install 'vtfset[ray]'"


class RayMissing(RuntimeError):
    """--executor ray on a machine without Ray."""


class ClusterFailed(StageRefused):
    """Ray itself failed (it could not start or join a cluster, its raylet or GCS died mid-run):
    the run stops in one line, exit 2, and a rerun resumes from the finished items."""


class ClusterRefused(StageRefused):
    """The cluster cannot run this workspace (a node cannot see or write it); nothing was scheduled."""


def require_ray():
    try:
        import ray
    except ImportError:
        raise RayMissing(f"--executor ray needs Ray, an optional extra: {INSTALL}") from None
    return ray


# -- what runs on the workers ------------------------------------------------------------------------
def run_once(task: Task, budget: Budget) -> Outcome:
    """run_task, unless an earlier attempt of this very task (same run, same fingerprint) already
    published its item and then died before Ray heard back: a retry must not do the item twice."""
    ws = Workspace(task.workspace)
    record = ws.record(task.stage.name, task.item.id)
    if record is not None and record.get("run") == task.run_id and record.get("fingerprint") == task.fingerprint:
        ws.log_event(run=task.run_id, stage=task.stage.name, item=task.item.id, event="already_done")
        return Outcome(task.stage.name, task.item.id, True, float(record.get("seconds", 0.0)),
                       started=float(record.get("started", 0.0)))
    return run_task(task, budget)


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0][:300] if text else "no message"


class StageActor:
    """A long-lived worker for a GPU stage: one process, so the stage's cached onnxruntime session
    is made once per actor and reused for every clip it is given."""

    def run(self, task: Task, budget: Budget) -> Outcome:
        return run_once(task, budget)


def probe_workspace(root: str, token_file: str, token: str, node_id: str) -> dict:
    """On one node: can it see the driver's file in the workspace, and write, read and delete its own?"""
    from .. import __version__

    facts = {"node": node_id, "host": socket.gethostname(), "version": __version__, "problem": ""}
    try:
        seen = Path(token_file).read_text()
    except OSError as e:
        facts["problem"] = (f"cannot read {token_file}, which the driver wrote into the workspace "
                            f"({e.strerror or e}): {root} is not the same shared folder on this node")
        return facts
    if seen != token:
        facts["problem"] = (f"{token_file} holds another run's probe: {root} on this node is a different "
                            "folder from the driver's (not shared storage)")
        return facts
    mine = Path(token_file).with_name(f"node-{node_id}")
    try:
        mine.write_text(node_id)
        if mine.read_text() != node_id:
            facts["problem"] = f"{mine}: read back something other than what was written"
        mine.unlink()
    except OSError as e:
        facts["problem"] = f"cannot write, read and delete {mine} ({e.strerror or e})"
    return facts


# -- the driver side ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Cluster:
    """What the alive nodes offer, summed and at most per node."""

    nodes: tuple[dict, ...]
    cpus: float
    gpus: float
    node_cpus: float  # the most CPUs any one node has: more than this a task can never get
    node_memory: float  # bytes, the most any one node offers to tasks

    @classmethod
    def now(cls, ray) -> "Cluster":
        nodes = tuple(n for n in ray.nodes() if n.get("Alive"))
        res = [n.get("Resources", {}) for n in nodes]
        return cls(nodes, sum(r.get("CPU", 0.0) for r in res), sum(r.get("GPU", 0.0) for r in res),
                   max((r.get("CPU", 0.0) for r in res), default=0.0),
                   max((r.get("memory", 0.0) for r in res), default=0.0))


def _name(node: dict) -> str:
    return f"{node.get('NodeManagerAddress', '?')} (node {node.get('NodeID', '?')[:12]})"


class RayExecutor(Executor):
    """Runs tasks on a Ray cluster: `address` as `ray.init` takes it (None: RAY_ADDRESS, a cluster
    `ray start` began on this machine, or else a new local one; "auto"; "ray://host:10001"; or
    "host:6379"). A Ray session already open in this process (a notebook, the tests) is used as it is
    and left open."""

    name = "ray"

    def __init__(self, address: str | None = None, actors_per_gpu: int = 1, retries: int = RETRIES):
        self.ray = require_ray()
        self.address = address
        self.actors_per_gpu = max(1, actors_per_gpu)
        self.retries = retries
        self._owns_session = False

    def __enter__(self) -> RayExecutor:
        ray = self.ray
        if not ray.is_initialized():
            # Worker output goes to the Ray session's log files, not the console: each item's outcome,
            # error and traceback are in its record or failure record already.
            try:
                ray.init(address=self.address, include_dashboard=False, log_to_driver=False,
                         logging_level=logging.WARNING, configure_logging=True)
            except (ConnectionError, RuntimeError, ValueError, TimeoutError) as e:
                where = f"the cluster at --address {self.address}" if self.address else "a local Ray cluster"
                raise ClusterFailed(f"Ray could not start or join {where} ({type(e).__name__}: "
                                    f"{_first_line(e)}); nothing ran") from None
            self._owns_session = True
        return self

    def __exit__(self, *exc) -> None:
        if self._owns_session:
            self.ray.shutdown()
            self._owns_session = False

    @property
    def workers(self) -> int:
        """How many one-CPU items can run at once (the local executor's figure, for the start-up line)."""
        return int(Cluster.now(self.ray).cpus)

    def describe(self) -> str:
        c = Cluster.now(self.ray)
        gpus = f", {c.gpus:g} GPU(s)" if c.gpus else ", no GPU"
        return f"Ray cluster of {len(c.nodes)} node(s), {c.cpus:g} CPU(s){gpus}"

    # -- the workspace on every node -------------------------------------------------------------
    def check_workspace(self, root: str | Path, probe_fn: Callable = probe_workspace) -> list[dict]:
        """Probe every alive node; ClusterRefused naming each node that cannot use `root`."""
        ray = self.ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        root = Path(root).resolve()
        folder = root / PROBE_DIR / f"ray-probe-{uuid.uuid4().hex[:12]}"
        folder.mkdir(parents=True)
        token_file, token = folder / "driver", uuid.uuid4().hex
        token_file.write_text(token)
        probe = ray.remote(probe_fn)
        try:
            nodes = Cluster.now(ray).nodes
            refs = {probe.options(num_cpus=0, max_retries=1, scheduling_strategy=NodeAffinitySchedulingStrategy(
                n["NodeID"], soft=False)).remote(str(root), str(token_file), token, n["NodeID"]): n for n in nodes}
            ready, late = ray.wait(list(refs), num_returns=len(refs), timeout=PROBE_TIMEOUT_S)
            problems, facts = [], []
            for ref in ready:
                try:
                    fact = ray.get(ref)
                except self.ray.exceptions.RayError as e:
                    # The usual cause: vtfset (or the same Python environment) is not installed there.
                    first = str(e).strip().splitlines()[-1][:300] if str(e).strip() else type(e).__name__
                    problems.append(f"{_name(refs[ref])}: the probe task failed ({first}); every node "
                                    "needs the same Python environment with vtfset installed")
                    continue
                facts.append(fact)
                if fact["problem"]:
                    problems.append(f"{_name(refs[ref])} [{fact['host']}]: {fact['problem']}")
            for ref in late:
                ray.cancel(ref, force=True)
                problems.append(f"{_name(refs[ref])}: did not run a probe task within {PROBE_TIMEOUT_S:.0f} s")
        finally:
            for p in folder.iterdir() if folder.is_dir() else ():
                p.unlink(missing_ok=True)
            folder.rmdir() if folder.is_dir() else None
            try:
                folder.parent.rmdir()  # .tmp itself, unless another probe is using it
            except OSError:
                pass
        if problems:
            raise ClusterRefused(f"the workspace {root} must be one shared folder that every Ray node sees "
                                 f"at the same path and may write; {len(problems)} of {len(nodes)} node(s) "
                                 "cannot use it: " + "; ".join(problems))
        return facts

    # -- running --------------------------------------------------------------------------------------
    def plan(self, task: Task, cluster: Cluster) -> tuple[dict, Budget]:
        """Ray resource options and the Budget for one item of `task`'s stage."""
        res = task.stage.resources
        cpus = max(1, min(res.threads, int(cluster.node_cpus) or 1))
        memory = res.memory_mb * 2 ** 20
        if cluster.node_memory:
            memory = min(memory, int(cluster.node_memory))
        options = {"num_cpus": cpus, "memory": memory}
        gpu = bool(res.gpu and cluster.gpus)
        if gpu:
            options["num_gpus"] = 1.0 / self.actors_per_gpu
        return options, Budget(threads=cpus, gpu=gpu)

    def pool_size(self, options: dict, cluster: Cluster, tasks: int) -> int:
        """Actors for a GPU stage: `actors_per_gpu` per GPU, or on a cluster without GPUs as many as
        its CPUs hold at the stage's threads each; never more than there are items."""
        if "num_gpus" in options:
            size = int(round(cluster.gpus * self.actors_per_gpu))
        else:
            size = int(cluster.cpus // options["num_cpus"])
        return max(1, min(size, tasks))

    def run(self, tasks: Iterable[Task], on_outcome: Callable[[Outcome], None], streaming: bool = False) -> None:
        tasks = list(tasks)
        if not tasks:
            return
        for root in sorted({t.workspace for t in tasks}):
            self.check_workspace(root)
        cluster = Cluster.now(self.ray)
        options, budget = self.plan(tasks[0], cluster)  # one stage per call: the same for every task
        if tasks[0].stage.resources.gpu:
            self._run_on_actors(tasks, options, budget, cluster, on_outcome)
        else:
            slots = max(1, int(cluster.cpus // options["num_cpus"]))
            remote = self.ray.remote(run_once).options(max_retries=self.retries, retry_exceptions=False, **options)
            self._drive(tasks, lambda task: remote.remote(task, budget), slots, on_outcome)

    def _run_on_actors(self, tasks: list[Task], options: dict, budget: Budget, cluster: Cluster,
                       on_outcome: Callable[[Outcome], None]) -> None:
        size = self.pool_size(options, cluster, len(tasks))
        # Restarted without limit (a lost node moves its actors elsewhere); each item is retried at most
        # `retries` times, so an item that kills its actor every time is given up on, not looped on.
        actor_class = self.ray.remote(StageActor).options(max_restarts=-1, max_task_retries=self.retries, **options)
        actors = [actor_class.remote() for _ in range(size)]
        load = [0] * size
        placed: dict = {}

        def submit(task: Task):
            i = min(range(size), key=load.__getitem__)
            load[i] += 1
            ref = actors[i].run.remote(task, budget)
            placed[ref] = i
            return ref

        def finished(ref) -> None:
            load[placed.pop(ref)] -= 1

        try:
            self._drive(tasks, submit, size, on_outcome, finished)
        finally:
            for actor in actors:  # their CPUs and GPUs go back to the cluster for the next stage
                self.ray.kill(actor)

    def _drive(self, tasks: list[Task], submit, slots: int, on_outcome: Callable[[Outcome], None],
               finished: Callable | None = None) -> None:
        """Keep QUEUED_PER_SLOT x slots tasks in flight; report each outcome as it arrives."""
        ray = self.ray
        queue, in_flight = deque(tasks), {}
        try:
            while queue or in_flight:
                while queue and len(in_flight) < QUEUED_PER_SLOT * slots:
                    task = queue.popleft()
                    in_flight[submit(task)] = task
                done, _ = ray.wait(list(in_flight), num_returns=1)
                for ref in done:
                    task = in_flight.pop(ref)
                    if finished is not None:
                        finished(ref)
                    on_outcome(self._outcome(ref, task))
        except ray.exceptions.RayError as e:
            if isinstance(e, ray.exceptions.RayTaskError):
                raise  # an item's own error that escaped run_task: the workspace's, not Ray's
            raise ClusterFailed(f"the Ray cluster failed mid-run ({type(e).__name__}: {_first_line(e)}); "
                                f"{len(in_flight)} item(s) in flight are lost, finished items are kept: run the "
                                "same command again to resume (under Ray or the local executor)") from None
        except KeyboardInterrupt:
            print(f"stopping: cancelling {len(in_flight)} item(s) in flight; finished items are kept",
                  flush=True)
            for ref in in_flight:
                try:
                    ray.cancel(ref)
                except Exception:  # noqa: BLE001 - an actor task that already finished cannot be cancelled
                    pass
            raise Interrupted() from None

    def _outcome(self, ref, task: Task) -> Outcome:
        ray = self.ray
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as e:
            # run_task records every failure of the stage itself; what escapes it is the workspace's
            # (a full disk, a lost mount) and stops the run, as it does under the local executor.
            cause = getattr(e, "cause", None)
            if isinstance(cause, BaseException):
                raise cause from None
            raise
        except (ray.exceptions.WorkerCrashedError, ray.exceptions.RayActorError, ray.exceptions.NodeDiedError,
                ray.exceptions.OutOfMemoryError, ray.exceptions.ObjectLostError) as e:
            kind = type(e).__name__
            return record_failure(task, "worker_died", "WorkerDied",
                                  f"the Ray worker running this item died {1 + self.retries} times ({kind}): "
                                  "a native crash, the memory limit or a lost node")
