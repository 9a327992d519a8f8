"""`vtfset demo`, the README's first command, end to end: corpus, every stage, the trainer, its
evaluation and an animation, in a fresh folder; and its clean clips far from every flag's threshold,
so that the demo says "QA flags: none" on any CPU (figures differ in their last digits between
instruction sets, docs/architecture.md)."""

import re

import av
import pytest

from vtfset.cli import main
from vtfset.recipe import Recipe, finished
from vtfset.stages import declared_flags

pytestmark = pytest.mark.slow

# A clean demo clip's figure is at most this share of its threshold (its threshold at most this share
# of it, for a figure where lower is worse): far enough that no CPU's rounding moves it across
# (issue 39; rerun on another instruction set, figures moved by under 3%: tests/test_isa.py).
MARGIN = 0.7
# Three figures the stand-in head cannot keep that far, with the margin they do keep and why (the
# human stand-in head of issue 41 and the learned sync model of issue 42 are meant to lift them).
# Each limit sits above the largest value measured (blur 0.84, jitter 0.80, sync 0.79): jitter's and
# sync's, which go through the models, by more than the 7% the demo's jitter moved between an
# AVX-512 and an AVX2 machine; blur, read from decoded pixels, did not move under held libraries.
NARROWER = {
    # Crete's blur reads 0.35-0.6 on sharp real faces; the stand-in's smooth, untextured skin reads
    # 0.47-0.56, and the threshold cannot rise: a blur of 3% of the face reads 0.70.
    "blur": 0.9,
    # Face Mesh reads the mannequin's features unsteadily (docs/fit.md): the fit's shake on the demo,
    # 0.0028-0.0052, is 2-4x its true motion's.
    "jitter": 0.9,
    # The synthetic sync model's in-sync peaks reach down to 0.54, another clip's audio up to 0.36.
    "sync_correlation": 0.9,
}


def test_the_demo_runs_every_step_and_says_where_everything_is(demo_run, tmp_path):
    out, work = demo_run.out, demo_run.work
    assert demo_run.code == 0, out
    assert "QA flags: none" in out and "| train |" in out
    assert "training the tiny VividTalker model" in out and "lve_mm" in out
    animated = sorted((work / "train").glob("animate-*.mp4"))
    assert len(animated) == 1 and "jaw opening" in out
    # The animation visibly opens and closes the mouth (8 + 8 epochs moved the jaw by 0.8 degrees).
    low, high = map(float, re.search(r"jaw opening (-?[\d.]+)-(-?[\d.]+) degrees", out).groups())
    assert high - low >= 3.0, out
    with av.open(str(animated[0])) as video:
        assert video.streams.video and video.streams.audio
    assert main(["shards", "validate", str(work)]) == 0
    (tmp_path / "notes.txt").write_text("a user's own file")
    assert main(["demo", "--workdir", str(tmp_path)]) == 2  # a folder that is not its own is refused


def closeness(value: float, threshold: float, worse: str, metric: str) -> float:
    """How far towards its threshold a figure is: 1 at the threshold, 0 at the best value. A score in
    [0, 1] where lower is worse is judged by its shortfall from 1, as QA does (qa/metrics.py)."""
    if metric == "detection_score":
        return (1 - value) / (1 - threshold)
    if worse == "above":
        return value / threshold
    return threshold / value if value > 0 else float("inf")


def test_every_demo_clip_is_far_from_every_flags_threshold(demo_run):
    config = Recipe.named("demo").config
    rendered = finished(demo_run.work, "render")
    assert len(rendered) == 6
    judged = set()
    for clip, record in rendered.items():
        for _, flag in declared_flags():
            value = record.result["metrics"].get(flag.figure) if flag.figure else None
            if value is None:  # not judged on this clip (docs/qa-guide.md says when)
                continue
            value = abs(value) if flag.absolute else value
            near = closeness(value, flag.limit(config), flag.worse, flag.figure)
            margin = NARROWER.get(flag.figure, MARGIN)
            assert near <= margin, f"{clip}: {flag.figure} {value} is {near:.2f} of the way to {flag.threshold}"
            judged.add(flag.figure)
    # The figures the demo's faces must keep clear of are all measured.
    assert {"landmark_error", "jitter", "face_size_px", "blur", "sync_correlation", "fit_residual_px"} <= judged
    for subject in finished(demo_run.work, "identity").values():
        for clip, figures in subject.result["clips"].items():
            assert figures["distance"] <= MARGIN * config.identity.flag_distance, (clip, figures)


def test_a_view_plans_each_stage_once_and_answers_as_one_off_queries(demo_run, monkeypatch):
    from vtfset.runner.plan import Planner
    from vtfset.recipe import workspace_view

    one_off = {stage: set(finished(demo_run.work, stage)) for stage in ("render", "crop", "identity")}
    planned = []
    plan = Planner.plan
    monkeypatch.setattr(Planner, "plan", lambda self, stage, prepared: planned.append(stage.name) or
                        plan(self, stage, prepared))
    workspace = workspace_view(demo_run.work)
    answers = {stage: set(workspace.finished(stage)) for stage in ("render", "crop", "identity")}
    assert answers == one_off and len(answers["render"]) == 6
    assert planned == [s.name for s in workspace.stages][:len(planned)] and len(planned) == len(set(planned))
    assert planned[-1] == "identity"  # planned as far as the questions went, each stage once


def test_a_review_decision_after_the_build_names_the_rebuild_and_the_rerun_makes_it(demo_run, tmp_path, capsys):
    """A reviewer's decision makes the built dataset stale: the dataset commands say so and name
    the command that rebuilds it, instead of "no finished dataset yet" (issue 43)."""
    import shutil

    from vtfset.qa.decisions import Decision, append_decision, decisions_path, now

    work = tmp_path / "w"
    shutil.copytree(demo_run.work, work, ignore=shutil.ignore_patterns("train"))
    clip = sorted(finished(work, "render"))[0]
    append_decision(decisions_path(work), Decision(clip, "accept", "", now(), "test"))
    capsys.readouterr()
    assert main(["stats", str(work)]) == 2
    err = capsys.readouterr().err
    assert "is out of date" in err and f"vtfset run --workdir {work}" in err
    assert main(["run", "--workdir", str(work)]) == 0
    assert main(["stats", str(work)]) == 0


def test_rejecting_the_last_clips_of_a_split_fails_that_split_naming_them(demo_run, tmp_path, capsys):
    """A review that would empty a split is refused before its shards are written, naming the split
    and the rejected clips (issue 43); the dataset commands then say the dataset is out of date."""
    import json
    import shutil

    from vtfset.qa.decisions import Decision, append_decision, decisions_path, now

    work = tmp_path / "w"
    shutil.copytree(demo_run.work, work, ignore=shutil.ignore_patterns("train"))
    (split,) = finished(work, "split").values()
    train = next(s["members"] for s in split.result["splits"] if s["id"] == "train")
    for clip in train:
        append_decision(decisions_path(work), Decision(clip, "reject", "", now(), "test"))
    capsys.readouterr()
    assert main(["run", "--workdir", str(work)]) == 1  # items failed: the train split
    failure = json.loads((work / "shard" / "_failed" / "train.json").read_text())
    assert failure["reason"] == "split_too_small" and all(clip in failure["message"] for clip in train)
    assert "shard.min_samples" in failure["message"]
    assert sorted(finished(work, "shard")) == ["test", "val"]  # the other splits were rebuilt
    stats = json.loads((work / "stats" / "_failed" / "dataset.json").read_text())
    assert stats["reason"] == "split_missing" and "train" in stats["message"]  # no dataset without its train split
    capsys.readouterr()
    assert main(["shards", "validate", str(work)]) == 2
    assert "is out of date" in capsys.readouterr().err
