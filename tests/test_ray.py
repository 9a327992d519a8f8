"""The Ray executor on a local Ray cluster (127.0.0.1, 2 CPUs, no dashboard), started once for the
module: the same outputs as the local executor, byte for byte, for the toy stages and for the real
recipe; a worker killed mid-item is retried and its item done exactly once; a killed driver's run
resumes under the local executor; a node that cannot see the workspace refuses the run."""

import hashlib
import logging
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
import ray
import toystages
from raytoys import first_killed_once, run_toys, second_killed_once, toy_stages
from vtfset.cli import main
from vtfset.recipe import PipelineConfig, finished_outputs, recipe_path
from vtfset.dataset import read_index
from vtfset.runner import LocalExecutor
from vtfset.runner.ray import ClusterRefused, RayExecutor, probe_workspace
from vtfset.stages import RECIPE
from vtfset.synth.corpus import CorpusConfig, write_corpus
from vtfset.workspace import Workspace

TESTS = Path(__file__).parent


@pytest.fixture(scope="module")
def cluster():
    # Ray's workers inherit the driver's environment: they must import the toy stages (this folder)
    # by name, as they import vtfset's own.
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(TESTS), old) if p)
    # address="local": always a new single-machine cluster, never one found through RAY_ADDRESS. (Ray
    # 2.61 replaces a 127.0.0.1 node address by the machine's own, by design, so none is given.)
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level=logging.ERROR, log_to_driver=False)
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()
        if old is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old


def outputs(root: Path, stages=("first", "second", "third", "subject", "dataset")) -> dict[str, bytes]:
    """Every finished item's files except records (which carry times and run ids)."""
    out = {}
    for stage in stages:
        for p in sorted((root / stage).rglob("*")):
            rel = p.relative_to(root)
            if p.is_file() and p.name != "record.json" and not rel.parts[1].startswith((".", "_")):
                out[str(rel)] = p.read_bytes()
    return out


def done_counts(ws: Workspace) -> Counter:
    return Counter((e["stage"], e["item"]) for e in ws.events() if e["event"] == "done")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The toy recipe under the local executor: what the Ray runs must reproduce."""
    root = tmp_path_factory.mktemp("toy-local")
    videos = toystages.make_videos(root / "in", 4)
    summary = run_toys(root / "w", videos, LocalExecutor(2))
    return root, videos, outputs(root / "w"), summary


@pytest.mark.slow  # a Ray cluster
def test_toy_recipe_gives_the_local_executors_outputs(cluster, reference, tmp_path):
    root, videos, expected, local = reference
    summary = run_toys(tmp_path / "w", videos, RayExecutor())
    assert {s: c["done"] for s, c in summary["stages"].items()} == {s: c["done"] for s, c in local["stages"].items()}
    assert summary["stages"]["third"]["done"] == 8 and not any(c["failed"] for c in summary["stages"].values())
    assert outputs(tmp_path / "w") == expected
    assert max(done_counts(Workspace(tmp_path / "w")).values()) == 1
    # A second run finds everything fresh and schedules nothing.
    again = run_toys(tmp_path / "w", videos, RayExecutor())
    assert all(c["ran"] == 0 for c in again["stages"].values())


@pytest.mark.slow  # a Ray cluster
def test_killed_workers_are_retried_and_each_item_is_done_once(cluster, reference, tmp_path):
    root, videos, expected, _ = reference
    inputs = tmp_path / "in"
    videos = toystages.make_videos(inputs, len(videos))
    # v01's first stage dies in a Ray task, v02's second stage kills its actor.
    (inputs / "kill-first-v01").touch()
    (inputs / "kill-second-v02").touch()
    stages = toy_stages(first_killed_once, second_killed_once)
    ws = Workspace(tmp_path / "w")
    summary = run_toys(ws.root, videos, RayExecutor(), stages)
    assert (inputs / "killed-first-v01").is_file() and (inputs / "killed-second-v02").is_file()
    assert not any(c["failed"] for c in summary["stages"].values()), summary
    starts = Counter((e["stage"], e["item"]) for e in ws.events() if e["event"] == "start")
    assert starts[("first", "v01")] == 2 and starts[("second", "v02")] == 2  # the lost attempt and the retry
    assert max(done_counts(ws).values()) == 1 and len(done_counts(ws)) == 4 + 4 + 8 + 3 + 1
    assert outputs(ws.root) == expected
    assert sorted(p.name for p in ws.stage_dir("first").iterdir() if p.is_dir() and not p.name.startswith(".")) == \
        ["v00", "v01", "v02", "v03"]  # and no _failed folder: the lost attempts left no failure behind


DRIVER = """
import json, sys
from pathlib import Path
import raytoys, toystages
from vtfset.runner.ray import RayExecutor
address, workdir, inputs, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
summary = raytoys.run_toys(Path(workdir), toystages.make_videos(Path(inputs), n), RayExecutor(address))
print(json.dumps(summary))
"""


@pytest.mark.slow  # a Ray cluster
def test_a_killed_driver_resumes_under_the_local_executor(cluster, tmp_path):
    # Ray finishes the tasks a dead driver had in flight (2 per CPU): enough items, each slow (its
    # input says SLOW: the cluster's workers do not see this test's environment), that the kill
    # still lands mid-stage.
    n = 12
    ws = Workspace(tmp_path / "w")
    toystages.make_videos(tmp_path / "in", n, slow=True)
    proc = subprocess.Popen([sys.executable, "-c", DRIVER, cluster, str(ws.root), str(tmp_path / "in"), str(n)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 60
    while sum(e["event"] == "done" and e["stage"] == "second" for e in ws.events()) < 2:
        assert proc.poll() is None, proc.communicate()[1].decode()[-2000:]
        assert time.time() < deadline, "the Ray driver never finished two items of the second stage"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    # Ray stops a dead driver's tasks; wait until nothing writes any more before resuming.
    before, still = ws.events(), 0
    while still < 4:
        time.sleep(0.5)
        now = ws.events()
        still = still + 1 if now == before else 0
        before = now
    done_before = {(e["stage"], e["item"]) for e in before if e["event"] == "done"}
    assert 2 <= len([d for d in done_before if d[0] == "second"]) < n, "the kill did not land mid-stage"

    videos = toystages.make_videos(tmp_path / "in", n)
    resumed = run_toys(ws.root, videos, LocalExecutor(2))
    restarted = {(e["stage"], e["item"]) for e in ws.events() if e["run"] == resumed["run"] and e["event"] == "start"}
    assert not restarted & done_before, "a finished item ran again"
    assert max(done_counts(ws).values()) == 1
    clean = tmp_path / "clean"
    run_toys(clean, videos, LocalExecutor(2))
    assert outputs(ws.root) == outputs(clean)


def blind_probe(root, token_file, token, node_id):
    """A node whose folder at the workspace's path is not the driver's: the driver's file is not there."""
    return probe_workspace(root, token_file + "-not-here", token, node_id)


@pytest.mark.slow  # a Ray cluster
def test_a_node_that_cannot_see_the_workspace_refuses_the_run(cluster, tmp_path):
    (tmp_path / "w").mkdir()
    with RayExecutor() as ex:
        facts = ex.check_workspace(tmp_path / "w")
        assert [f["problem"] for f in facts] == [""] and len(facts) == len([n for n in ray.nodes() if n["Alive"]])
        with pytest.raises(ClusterRefused) as refused:
            ex.check_workspace(tmp_path / "w", blind_probe)
    message = str(refused.value)
    node = ray.nodes()[0]
    assert str(tmp_path / "w") in message and node["NodeID"][:12] in message and "not the same shared folder" in message
    assert not (tmp_path / "w" / ".tmp").exists(), "the probe left its files behind"


def test_the_probe_names_what_a_node_cannot_do(tmp_path):
    token_file = tmp_path / ".tmp" / "p" / "driver"
    token_file.parent.mkdir(parents=True)
    token_file.write_text("abc")
    assert probe_workspace(str(tmp_path), str(token_file), "abc", "n1")["problem"] == ""
    assert "different folder" in probe_workspace(str(tmp_path), str(token_file), "xyz", "n1")["problem"]
    # Something in the way of the node's own file (root may write anywhere, so no permission trick).
    (token_file.parent / "node-n1").mkdir()
    assert "cannot write, read and delete" in probe_workspace(str(tmp_path), str(token_file), "abc", "n1")["problem"]


def test_executor_ray_without_ray_says_how_to_install_it(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now fails as it does without the extra
    code = main(["run", "--executor", "ray", "--pipeline", str(tmp_path / "r.toml"), "--manifest",
                 str(tmp_path / "m.csv"), "--workdir", str(tmp_path / "w")])
    err = capsys.readouterr().err
    assert code == 2 and "pip install 'vtfset[ray]'" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "w").exists()


def test_ray_options_follow_the_declared_resources_and_the_cluster():
    from vtfset.runner.execute import Task
    from vtfset.runner.ray import Cluster
    from vtfset.runner.stage import ConfigView, Item

    stages = {s.name: s for s in RECIPE}

    def task(name):
        return Task("/w", stages[name], Item("x", None), {}, ConfigView(PipelineConfig(), ()), "fp", "run")

    ex = RayExecutor()
    gpus = Cluster(nodes=(), cpus=32.0, gpus=2.0, node_cpus=16.0, node_memory=64 * 2 ** 30)
    options, budget = ex.plan(task("encode"), gpus)
    assert options == {"num_cpus": 2, "memory": 2048 * 2 ** 20, "num_gpus": 1.0} and budget.gpu and budget.threads == 2
    assert ex.pool_size(options, gpus, 100) == 2 and ex.pool_size(options, gpus, 1) == 1
    assert RayExecutor(actors_per_gpu=3).plan(task("encode"), gpus)[0]["num_gpus"] == pytest.approx(1 / 3)
    assert RayExecutor(actors_per_gpu=3).pool_size({"num_gpus": 1 / 3}, gpus, 100) == 6
    options, budget = ex.plan(task("track"), gpus)
    assert options == {"num_cpus": 2, "memory": 1024 * 2 ** 20} and not budget.gpu
    # No GPU: the encoder's actors ask for CPUs, as many as the cluster holds; a small node caps a
    # task's CPUs and memory so that it can be scheduled at all.
    small = Cluster(nodes=(), cpus=3.0, gpus=0.0, node_cpus=1.0, node_memory=512 * 2 ** 20)
    options, budget = ex.plan(task("encode"), small)
    assert options == {"num_cpus": 1, "memory": 512 * 2 ** 20} and not budget.gpu and budget.threads == 1
    assert ex.pool_size(options, small, 100) == 3


def test_executor_ray_refuses_local_pool_options(capsys, tmp_path):
    base = ["run", "--pipeline", str(tmp_path / "r.toml"), "--manifest", str(tmp_path / "m.csv"),
            "--workdir", str(tmp_path / "w")]
    assert main(base + ["--executor", "ray", "--workers", "2"]) == 2
    assert "--workers 2 sizes the local process pool" in capsys.readouterr().err
    assert main(base + ["--address", "auto"]) == 2
    assert "--address names a Ray cluster; it needs --executor ray" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()


def declared_outputs(workdir: Path) -> dict[str, str]:
    """sha256 of every declared output file of every finished item of the recipe (records aside)."""
    ws = Workspace(workdir)
    out = {}
    for stage in RECIPE:
        for item_dir in sorted(ws.stage_dir(stage.name).glob("*/")):
            if item_dir.name.startswith((".", "_")) or not (item_dir / "record.json").is_file():
                continue
            for f in stage.outputs.values():
                target = item_dir / f.name
                for p in sorted([target] if target.is_file() else target.rglob("*")):
                    if p.is_file():
                        out[str(p.relative_to(workdir))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.mark.slow  # a Ray cluster, and the demo's pipeline twice
def test_the_demo_recipe_on_ray_gives_the_local_executors_bytes(cluster, tmp_path, capsys):
    """The shipped demo recipe, every stage from probe to stats with its own settings (the fit and
    the smoothing included), on demo-sized videos: Ray's workers run one BLAS thread and the local
    ones two, and every output file, shard and index.json must still be the same bytes."""
    manifest = write_corpus(tmp_path / "corpus", CorpusConfig(subjects=3, utterances=1, seconds=(1.6, 2.0), seed=5))
    args = ["run", "--pipeline", str(recipe_path("demo")), "--manifest", str(manifest)]
    assert main(args + ["--workdir", str(tmp_path / "local")]) == 0
    assert main(args + ["--workdir", str(tmp_path / "ray"), "--executor", "ray"]) == 0
    assert "Ray cluster of 1 node(s), 2 CPU(s), no GPU" in capsys.readouterr().out
    local, on_ray = declared_outputs(tmp_path / "local"), declared_outputs(tmp_path / "ray")
    for stage in ("fit", "smooth"):  # every clip went all the way
        assert len({k.split("/")[1] for k in local if k.startswith(f"{stage}/")}) == 3, stage
    assert on_ray == local
    (index_local,) = finished_outputs(tmp_path / "local", "stats", "index")
    (index_ray,) = finished_outputs(tmp_path / "ray", "stats", "index")
    assert index_ray.read_bytes() == index_local.read_bytes()
    assert all(len(s["sha256"]) == 64 for s in read_index(index_ray.parent)["shards"])


def _can_unshare_mounts() -> bool:
    probe = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs tmpfs /mnt"], capture_output=True)
    return probe.returncode == 0


@pytest.mark.slow  # a Ray cluster, and a second node joining it
def test_a_real_node_with_its_own_folder_at_the_workspace_path_is_named(cluster, tmp_path):
    """A second Ray node on this machine, in a mount namespace where the workspace's path is a private
    tmpfs: a folder at the same path that is not the shared one, as on a node whose mount is missing.
    Last in the module: the node leaves again, and the other tests assume a 1-node cluster."""
    if not _can_unshare_mounts():
        pytest.skip("needs `unshare -m` and mount (root or CAP_SYS_ADMIN) to give a node its own view")
    work = tmp_path / "w"
    work.mkdir()
    ray_bin = Path(sys.executable).with_name("ray")
    node = subprocess.Popen(["unshare", "-m", "sh", "-c", f"mount -t tmpfs tmpfs {work} && exec {ray_bin} start "
                             f"--address={cluster} --num-cpus=1 --block"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 60
        while len([n for n in ray.nodes() if n["Alive"]]) < 2:
            assert node.poll() is None and time.time() < deadline, "the second node never joined"
            time.sleep(0.2)
        (joined,) = [n for n in ray.nodes() if n["Alive"] and n["NodeID"] != ray.get_runtime_context().get_node_id()]
        with RayExecutor() as ex, pytest.raises(ClusterRefused) as refused:
            ex.check_workspace(work)
    finally:
        node.terminate()
        node.wait(timeout=60)
    message = str(refused.value)
    assert "1 of 2 node(s)" in message and joined["NodeID"][:12] in message
    assert "not the same shared folder on this node" in message and str(work) in message


def test_ray_failing_to_start_is_one_line_and_exit_2(monkeypatch, tmp_path, capsys):
    from vtfset.cli import main

    def refuse(**kwargs):
        raise ConnectionError("Could not find any running Ray instance. Please specify the one to connect to.")

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", refuse)
    videos = toystages.make_videos(tmp_path / "in", 1)
    from vtfset.manifest import write_manifest_csv

    write_manifest_csv(tmp_path / "m.csv", videos)
    assert main(["run", "--pipeline", str(recipe_path("demo")), "--manifest", str(tmp_path / "m.csv"),
                 "--workdir", str(tmp_path / "w"), "--executor", "ray", "--address", "10.0.0.1:6379"]) == 2
    err = capsys.readouterr().err
    assert "Ray could not start or join the cluster at --address 10.0.0.1:6379" in err and "Traceback" not in err


@pytest.mark.slow  # a Ray cluster
def test_ray_dying_mid_run_stops_in_one_line_and_the_rerun_resumes(cluster, reference, tmp_path, monkeypatch):
    from vtfset.runner.ray import ClusterFailed

    _, videos, expected, _ = reference
    videos = toystages.make_videos(tmp_path / "in", len(videos))
    real_wait, calls = ray.wait, []

    def dying(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise ray.exceptions.LocalRayletDiedError()
        return real_wait(*args, **kwargs)

    monkeypatch.setattr(ray, "wait", dying)
    with pytest.raises(ClusterFailed, match="the Ray cluster failed mid-run .*LocalRayletDiedError.*run the same "
                                            "command again to resume"):
        run_toys(tmp_path / "w", videos, RayExecutor())
    monkeypatch.setattr(ray, "wait", real_wait)
    summary = run_toys(tmp_path / "w", videos, RayExecutor())
    assert not any(c["failed"] for c in summary["stages"].values()) and outputs(tmp_path / "w") == expected
