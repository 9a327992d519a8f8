"""The stage API's promises beyond the basic runner: group items, declared outputs, speed-only keys
and the executor's thread budget."""

import dataclasses
import json
from collections import Counter
from pathlib import Path
from typing import TypedDict

import pytest
import toystages
from vtfset.recipe import PipelineConfig
from vtfset.encoder.config import EncodeConfig
from vtfset.runner import Budget, File, Listed, PerClip, PerGroup, Resources, Stage
from vtfset.workspace import Workspace


def started(ws: Workspace, run: str) -> Counter:
    return Counter(e["stage"] for e in ws.events() if e["run"] == run and e["event"] == "start")


def test_group_stages_get_their_members_and_upstream_groups(tmp_path):
    videos = toystages.make_videos(tmp_path / "in", 4)  # subjects s0 (v00, v03), s1, s2
    ws = Workspace(tmp_path / "w")
    toystages.run(ws.root, videos, workers=1)
    s0 = ws.record("subject", "s0")
    assert s0["result"] == {"clips": ["v00-c0", "v00-c1", "v03-c0", "v03-c1"], "videos": ["v00", "v03"]}
    assert s0["members"] == ["v00-c0", "v00-c1", "v03-c0", "v03-c1"] and s0["video_id"] is None
    assert json.loads((ws.item_dir("dataset", "dataset") / "dataset.json").read_text()) == {"s0": 4, "s1": 2, "s2": 2}


def test_a_failed_member_leaves_its_group_and_the_group_reruns_when_it_returns(tmp_path):
    videos = toystages.make_videos(tmp_path / "in", 4, bad=(3,))
    ws = Workspace(tmp_path / "w")
    toystages.run(ws.root, videos, workers=1)
    assert ws.record("subject", "s0")["result"]["clips"] == ["v00-c0", "v00-c1"]
    (tmp_path / "in" / "v03.bin").write_bytes(b"fixed")
    r = toystages.run(ws.root, videos, workers=1)
    assert started(ws, r["run"]) == Counter({"first": 1, "second": 1, "third": 2, "subject": 1, "dataset": 1})
    assert len(ws.record("subject", "s0")["result"]["clips"]) == 4


def speedy(item, inputs, config, out, budget: Budget) -> dict:
    (out / "budget.json").write_text(json.dumps({"threads": budget.threads, "precision": config.encode.precision}))
    return {"threads": budget.threads}


SPEEDY = [toystages.STAGES[0],
          Stage("speedy", "1", speedy, config=("encode",), after=("first",),
                outputs={"budget": File("budget.json", "json")}, resources=Resources(threads=1))]


def test_speed_keys_rerun_nothing_and_result_keys_rerun(tmp_path):
    videos = toystages.make_videos(tmp_path / "in", 2)
    ws = Workspace(tmp_path / "w")
    base = PipelineConfig()
    toystages.run(ws.root, videos, base, workers=1, stages=SPEEDY)
    faster = dataclasses.replace(base, encode=EncodeConfig(batch_size=7, threads=3))
    r = toystages.run(ws.root, videos, faster, workers=1, stages=SPEEDY)
    assert started(ws, r["run"]) == Counter()
    int8 = dataclasses.replace(base, encode=EncodeConfig(precision="int8"))
    r = toystages.run(ws.root, videos, int8, workers=1, stages=SPEEDY)
    assert started(ws, r["run"]) == Counter({"speedy": 2})


@pytest.mark.parametrize("workers, declared, expected", [
    (2, 1, 1),  # 8 cores over two workers: 4 each, but the stage can use 1 well
    (2, 3, 3),  # ... and this one 3
    (2, 6, 4),  # ... never more than a worker's share
    (1, 1, 8),  # alone, a task gets every core
])
def test_the_executor_hands_each_task_its_thread_budget(tmp_path, monkeypatch, workers, declared, expected):
    import vtfset.runner.local as local

    monkeypatch.setattr(local, "cores", lambda: 8)  # the budget is decided in the runner, not the workers
    videos = toystages.make_videos(tmp_path / "in", 2)
    ws = Workspace(tmp_path / "w")
    stages = [SPEEDY[0], dataclasses.replace(SPEEDY[1], resources=Resources(threads=declared))]
    toystages.run(ws.root, videos, workers=workers, stages=stages)
    assert {ws.record("speedy", v.video_id)["result"]["threads"] for v in videos} == {expected}


def test_a_done_item_whose_declared_file_vanished_reruns(tmp_path):
    videos = toystages.make_videos(tmp_path / "in", 2)
    ws = Workspace(tmp_path / "w")
    toystages.run(ws.root, videos, workers=1)
    (ws.item_dir("second", "v01") / "second.txt").unlink()
    r = toystages.run(ws.root, videos, workers=1)
    assert started(ws, r["run"])["second"] == 1
    assert (ws.item_dir("second", "v01") / "second.txt").is_file()


def test_a_damaged_record_reruns_its_item(tmp_path):
    videos = toystages.make_videos(tmp_path / "in", 2)
    ws = Workspace(tmp_path / "w")
    toystages.run(ws.root, videos, workers=1)
    ws.record_path("first", "v00").write_text('{"stage": "first", "item": "v00", "fingerprint": 3, "result": []}')
    r = toystages.run(ws.root, videos, workers=1)
    assert started(ws, r["run"])["first"] == 1


def sloppy(item, inputs, config, out, budget) -> dict:
    (out / "declared.txt").write_text("ok")
    (out / "stray.txt").write_text("not declared")
    return {}


def test_a_stage_writing_undeclared_files_fails_its_item(tmp_path):
    videos = toystages.make_videos(tmp_path / "in", 1)
    ws = Workspace(tmp_path / "w")
    stages = [Stage("sloppy", "1", sloppy, outputs={"text": File("declared.txt", "text/plain")})]
    r = toystages.run(ws.root, videos, workers=1, stages=stages)
    assert r["stages"]["sloppy"]["failure_reasons"] == [["output_contract", 1]]
    assert "stray.txt" in ws.failure("sloppy", "v00")["message"]


def test_a_new_stage_of_each_kind_is_one_declaration(tmp_path):
    """Per clip, per subject and whole dataset, appended to a recipe: nothing else changes."""
    def count(item, inputs, config, out, budget):
        upstream = inputs["third"]
        n = len(upstream) if isinstance(upstream, dict) else 1
        (out / "n.txt").write_text(str(n))
        return {"n": n}

    extra = [Stage(f"count_{name}", "1", count, after=("third",), items=kind, outputs={"n": File("n.txt", "text/plain")})
             for name, kind in (("clip", PerClip("first", "clips")), ("subject", PerGroup("third", "subject")),
                                ("all", PerGroup("third", "dataset")))]
    videos = toystages.make_videos(tmp_path / "in", 3)
    ws = Workspace(tmp_path / "w")
    r = toystages.run(ws.root, videos, workers=1, stages=toystages.STAGES + extra)
    assert [r["stages"][s.name]["done"] for s in extra] == [6, 3, 1]
    assert ws.record("count_all", "dataset")["result"] == {"n": 6}


def test_the_architecture_doc_lists_every_stage_of_the_registry_in_its_order():
    import re
    from pathlib import Path

    from vtfset.stages import RECIPE

    doc = (Path(__file__).resolve().parent.parent / "docs" / "architecture.md").read_text()
    table = doc.split("## Stages", 1)[1].split("\n\n", 1)[1].split("\n\n", 1)[0]
    listed = re.findall(r"^\| `([a-z_]+)` \|", table, flags=re.M)
    assert listed == [s.name for s in RECIPE], listed
    for stage in RECIPE:  # each row names the stage's own module
        assert f"`stages/{stage.run.__module__.rsplit('.', 1)[1]}.py`" in table, stage.name


def assign(item, inputs, config, out, budget) -> dict:
    """A lister: groups of clips, by video, except that seed 1 merges v01's and v02's (and drops g2)."""
    by_video: dict[str, list[str]] = {}
    for clip in sorted(inputs["third"]):
        by_video.setdefault(clip.split("-")[0], []).append(clip)
    videos = sorted(by_video)
    groups = {f"g{i}": by_video[v] for i, v in enumerate(videos)}
    if config.split.seed == 1:
        groups["g1"] = groups["g1"] + groups.pop("g2")
    (out / "groups.json").write_text(json.dumps(groups))
    return {"groups": [{"id": g, "members": members} for g, members in sorted(groups.items())]}


def pack(item, inputs, config, out, budget) -> dict:
    """A listed stage: one item per group the lister lists, reading its members' results."""
    texts = {clip: result.path("text").read_text() for clip, result in inputs["third"].items()}
    (out / "pack.txt").write_text("".join(texts[c] for c in sorted(texts)))
    return {"members": sorted(texts)}


LISTING = toystages.STAGES[:3] + [
    Stage("assign", "1", assign, config=("split",), after=("third",), items=PerGroup("third", by="dataset"),
          outputs={"groups": File("groups.json", "json")}),
    Stage("pack", "1", pack, after=("assign", "third"), items=Listed("assign", "groups"),
          outputs={"text": File("pack.txt", "text/plain")}),
]


def test_a_listed_stage_runs_a_group_per_entry_and_reruns_or_retires_only_the_groups_that_changed(tmp_path):
    videos = toystages.make_videos(tmp_path / "in", 3)
    ws = Workspace(tmp_path / "w")
    toystages.run(ws.root, videos, workers=1, stages=LISTING)
    assert ws.record("pack", "g1")["result"]["members"] == ["v01-c0", "v01-c1"]
    assert ws.record("pack", "g1")["members"] == ["v01-c0", "v01-c1"]
    assert "v02-c1 n=1" in (ws.item_dir("pack", "g2") / "pack.txt").read_text()

    again = toystages.run(ws.root, videos, workers=1, stages=LISTING)
    assert started(ws, again["run"]) == Counter()

    merged = dataclasses.replace(PipelineConfig(), split=dataclasses.replace(PipelineConfig().split, seed=1))
    r = toystages.run(ws.root, videos, merged, workers=1, stages=LISTING)
    # The lister reran, so the groups it still lists rerun (their entry is part of their input: a
    # rejected clip reruns only its split's shard because the split stage does not rerun for it,
    # tests/test_dataset_stages.py); g2 is listed no more and moves aside.
    assert started(ws, r["run"]) == Counter({"assign": 1, "pack": 2})
    assert ws.record("pack", "g1")["result"]["members"] == ["v01-c0", "v01-c1", "v02-c0", "v02-c1"]
    assert not ws.item_dir("pack", "g2").exists() and r["stages"]["pack"]["retired"] == 1
    assert [p.name.split("-")[0] for p in (ws.root / "pack" / "_retired").iterdir()] == ["g2"]
    assert r["stages"]["pack"]["done"] == 2


class CountResult(TypedDict):
    count: int
    share: float | None


def counting(item, inputs, config, out, budget) -> dict:
    (out / "count.txt").write_text("x")
    content = Path(item.video.path).read_bytes()
    return {"count": 2, "share": None} if content == b"ok" else {"count": "two", "share": 0.5}


def test_a_result_that_breaks_its_declared_contract_fails_its_item_naming_the_key(tmp_path):
    videos = toystages.make_videos(tmp_path / "in", 2)
    Path(videos[1].path).write_bytes(b"odd")
    stages = [Stage("counting", "1", counting, outputs={"text": File("count.txt", "text/plain")}, result=CountResult)]
    ws = Workspace(tmp_path / "w")
    r = toystages.run(ws.root, videos, workers=1, stages=stages)
    assert (r["stages"]["counting"]["done"], r["stages"]["counting"]["failed"]) == (1, 1)
    failure = ws.failure("counting", "v01")
    assert failure["reason"] == "output_contract"
    assert "'count' is str 'two'" in failure["message"] and "CountResult declares <class 'int'>" in failure["message"]
    assert not ws.item_dir("counting", "v01").exists()  # nothing published under a broken contract
    # A record edited (or damaged) after it was written so that it breaks the contract is not done:
    # the item reruns, rather than a reader finding `count` a string.
    path = ws.record_path("counting", "v00")
    record = json.loads(path.read_text())
    record["result"]["count"] = [5]
    path.write_text(json.dumps(record))
    r = toystages.run(ws.root, videos, workers=1, stages=stages)
    assert r["stages"]["counting"]["done"] == 1 and ws.record("counting", "v00")["result"]["count"] == 2
