"""The whole recipe on a tiny synthetic corpus, through identity, review, split, shard and stats:
the dataset it writes validates, reads back as the stages left it, honours the reviewers'
decisions, rebuilds byte for byte, and reruns only what a change touches."""

import json
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import webdataset as wds
from pipeline_fixtures import tiny_recipe
from vtfset.cli import main
from vtfset.dataset import iter_samples, read_index
from vtfset.qa.decisions import Decision, append_decision, decisions_path
from vtfset.recipe import finished, finished_outputs, output_path
from vtfset.synth.corpus import CorpusConfig, write_corpus
from vtfset.workspace import Workspace

pytestmark = pytest.mark.slow

RECIPE = tiny_recipe("dataset-test", train=0.5, val=0.25, test=0.25)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """Four stand-in subjects, one 1.3 s utterance each, through every stage."""
    root = tmp_path_factory.mktemp("dataset-stages")
    manifest = write_corpus(root / "corpus", CorpusConfig(subjects=4, utterances=1, seconds=(1.3, 1.3),
                                                          size=(320, 180), seed=3))
    (root / "recipe.toml").write_text(RECIPE)
    args = ["run", "--pipeline", str(root / "recipe.toml"), "--manifest", str(manifest), "--workdir", str(root / "w")]
    assert main(args) == 0
    return root, args


def dataset_of(workdir: Path) -> Path:
    (index,) = finished_outputs(workdir, "stats", "index")
    return index.parent


def started(ws: Workspace, run: str) -> Counter:
    return Counter(e["stage"] for e in ws.events() if e["run"] == run and e["event"] == "start")


def last_run(ws: Workspace) -> str:
    return ws.events()[-1]["run"]


def test_the_dataset_validates_and_has_every_clip_once_in_one_split(built, capsys):
    root, _ = built
    dataset = dataset_of(root / "w")
    assert main(["shards", "validate", str(root / "w")]) == 0
    assert main(["stats", str(dataset)]) == 0
    assert "| Subjects |" in capsys.readouterr().out
    index = read_index(dataset)
    splits = {s: e["subject_ids"] for s, e in index["splits"].items()}
    assert sorted(sum(splits.values(), [])) == sorted(set(sum(splits.values(), [])))  # subject-disjoint
    assert sum(e["samples"] for e in index["splits"].values()) == len(finished(root / "w", "crop")) == 4
    from vtfset.dataset.reader import iter_samples

    # Each sample names its source by the manifest's URL or the file's name, never the engineer's path.
    sources = [sample["json"]["source"] for sample in iter_samples(dataset)]
    assert len(sources) == 4 and all("/" not in s and s.endswith(".mp4") for s in sources)


def test_the_trainer_takes_the_workspace_as_its_shards(built, tmp_path, capsys):
    root, _ = built
    config = tmp_path / "small.toml"
    config.write_text('name = "small"\n[vqvae]\nd_model = 16\nlayers = 1\nheads = 2\ncodebook_size = 16\n'
                      'code_dim = 8\n[transformer]\nd_model = 16\nlayers = 1\nheads = 2\n'
                      '[vqvae_optim]\nepochs = 1\n[transformer_optim]\nepochs = 1\n')
    assert main(["train", "--shards", str(root / "w"), "--config", str(config), "--out", str(tmp_path / "run")]) == 0
    train_clips = read_index(dataset_of(root / "w"))["splits"]["train"]["samples"]
    assert f"train small: {train_clips} clips" in capsys.readouterr().out
    assert (tmp_path / "run" / "model.pt").is_file()


def test_webdataset_and_tarfile_readers_give_the_stages_arrays(built):
    root, _ = built
    dataset = dataset_of(root / "w")
    samples = {s["__key__"]: s for s in iter_samples(dataset)}
    urls = [str(dataset / entry["path"]) for entry in read_index(dataset)["shards"]]
    read_by_webdataset = {s["__key__"]: s for s in wds.WebDataset(urls, shardshuffle=False).decode()}
    assert set(read_by_webdataset) == set(samples)
    for key, sample in samples.items():
        with np.load(output_path(root / "w", "smooth", key, "coefficients")) as z:
            assert np.array_equal(sample["npz"]["exp"], z["exp"]) and np.array_equal(sample["npz"]["pose"], z["pose"])
        assert np.array_equal(read_by_webdataset[key]["npz"]["pose"], sample["npz"]["pose"])
        assert sample["json"]["qa"]["verdict"] == "unreviewed" and sample["json"]["synthetic"] is True
        assert len(sample["audio"]) == round(sample["json"]["frames"] * 16000 / 30)
        # The motion is the fit's; the fit's declared array rides along, listed in the json.
        assert sample["json"]["motion"] == "fit"
        assert sample["json"]["arrays"]["fit_residual_px"] == {"dtype": "float32", "shape": [], "stage": "fit"}
        with np.load(output_path(root / "w", "fit", key, "coefficients")) as z:
            assert np.array_equal(sample["npz"]["fit_residual_px"], z["residual_px"])
        with np.load(output_path(root / "w", "encode", key, "coefficients")) as z:
            assert np.array_equal(sample["npz"]["raw_pose"], z["pose"])  # the encoder's, for comparison


def test_the_shard_stage_writes_what_the_sample_spec_declares(built):
    """Every member, array and json field the shard stage writes is one SAMPLE declares, in its
    dtype and shape; a field or array added to the stage and not to the spec fails here."""
    import tarfile

    from vtfset.dataset.format import decode_npz
    from vtfset.dataset.schema import DECLARED, SAMPLE
    from vtfset.dataset.shards import iter_tar_samples

    root, _ = built
    dataset = dataset_of(root / "w")
    top_level = {field.name for field in SAMPLE.fields if "." not in field.name}
    for path in sorted(dataset.glob("*/*.tar")):
        with tarfile.open(path) as tar:  # read alone, not through the readers that use the spec
            assert all(m.isreg() and m.name.split(".", 1)[1] in SAMPLE.extensions for m in tar.getmembers())
        with open(path, "rb") as file:
            for key, members in iter_tar_samples(file):
                assert SAMPLE.member_problems(members) == [], key
                meta = json.loads(members["json"])
                assert SAMPLE.field_problems(meta) == [] and set(meta) <= top_level, (key, set(meta) - top_level)
                arrays = decode_npz(members["npz"])
                expected = {a.name: a for a in SAMPLE.arrays}
                expected.update({name: SAMPLE.declared(name, entry) for name, entry in meta[DECLARED].items()})
                assert set(arrays) == set(expected), key
                for name, value in arrays.items():
                    assert (value.dtype, value.shape) == (np.dtype(expected[name].dtype),
                                                          expected[name].shape_of(meta["frames"])), (key, name)


def test_a_rebuild_gives_the_same_bytes(built, tmp_path):
    root, args = built
    copy = tmp_path / "w"
    shutil.copytree(root / "w", copy)
    for stage in ("shard", "stats"):
        shutil.rmtree(copy / stage)
    assert main(args[:-1] + [str(copy)]) == 0
    assert read_index(dataset_of(copy))["shards"] == read_index(dataset_of(root / "w"))["shards"]


def test_a_rejected_clip_leaves_the_shards_and_only_its_split_reruns(built, tmp_path):
    root, args = built
    work = tmp_path / "w"
    shutil.copytree(root / "w", work)
    ws = Workspace(work)
    clip = sorted(finished(work, "review"))[0]
    append_decision(decisions_path(work), Decision(clip, "reject", "lips off the face", "2026-12-14T00:00:00Z", "t"))
    assert main(args[:-1] + [str(work)]) == 0
    run = last_run(ws)
    assert started(ws, run) == Counter({"review": 1, "shard": 1, "stats": 1})
    keys = {s["__key__"] for s in iter_samples(dataset_of(work))}
    assert clip not in keys and len(keys) == 3
    qa = read_index(dataset_of(work))["stats"]["qa"]
    assert qa["rejected"] == 1


def test_a_clip_the_identity_stage_flags_carries_identity_far_into_its_sample_the_stats_and_qa(built, tmp_path):
    """The identity stage's verdict travels: its record's flagged clip is flagged in the shard's json,
    counted by the stats and shown by the review page's index."""
    from vtfset.atomic import atomic_write_json
    from vtfset.qa.index import clips_index
    from vtfset.recipe import workspace_view

    root, args = built
    work = tmp_path / "w"
    shutil.copytree(root / "w", work)
    ws = Workspace(work)
    subject, identity = sorted(finished(work, "identity").items())[0]
    clip = sorted(identity.result["clips"])[0]
    record = ws.record("identity", subject)
    record["result"]["clips"][clip] = {**record["result"]["clips"][clip], "flagged": True}
    atomic_write_json(ws.record_path("identity", subject), record)
    for stage in ("shard", "stats"):  # the identity record changed under the same fingerprint: rebuild from it
        shutil.rmtree(work / stage)
    assert main(args[:-1] + [str(work)]) == 0
    samples = {s["__key__"]: s for s in iter_samples(dataset_of(work))}
    assert "identity_far" in samples[clip]["json"]["qa"]["flags"]
    assert all("identity_far" not in s["json"]["qa"]["flags"] for key, s in samples.items() if key != clip)
    assert json.loads((dataset_of(work) / "stats.json").read_text())["qa"]["flags"].get("identity_far") == 1
    assert [e["clip"] for e in clips_index(workspace_view(work)) if "identity_far" in e["flags"]] == [clip]


def test_a_changed_smoothing_weight_reruns_smooth_and_what_follows_only(built, tmp_path):
    root, args = built
    work = tmp_path / "w"
    shutil.copytree(root / "w", work)
    recipe = tmp_path / "recipe.toml"
    recipe.write_text(RECIPE + "[smooth]\nweights = [0.25, 0.25, 0.25, 0.25]\n")
    code = main(["run", "--pipeline", str(recipe), "--manifest", args[4], "--workdir", str(work)])
    assert code == 0
    ws = Workspace(work)
    ran = started(ws, last_run(ws))
    assert set(ran) == {"smooth", "agree", "render", "identity", "review", "split", "shard", "stats"}
    assert not {"probe", "track", "crop", "mesh", "encode"} & set(ran)
    meta = next(iter_samples(dataset_of(work)))["json"]
    assert set(meta["fingerprints"]) == {"crop", "encode", "smooth", "identity", "review"}
    assert json.dumps(meta["pack"]).count("sha256") == 1


def test_qa_calibrate_reports_every_metric_and_writes_a_fragment_the_recipe_accepts(built, tmp_path, capsys):
    import tomllib

    from vtfset.recipe import load_config
    from vtfset.stages import declared_flags

    root, _ = built
    out = tmp_path / "thresholds.toml"
    capsys.readouterr()
    assert main(["qa", "calibrate", str(root / "w"), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    for _, flag in declared_flags():
        assert flag.figure is None or flag.figure in printed
    fragment = tomllib.loads(out.read_text())
    assert set(fragment) >= {"render", "sync", "agree"} and "landmark_error" in fragment["render"]["thresholds"]
    recipe = tmp_path / "recipe.toml"
    recipe.write_text('name = "calibrated"\n' + out.read_text())
    config = load_config(recipe)  # every suggested key is a real one, in range
    assert config.render.thresholds.landmark_error == fragment["render"]["thresholds"]["landmark_error"]
    assert main(["qa", "calibrate", str(root / "w"), "--out", str(out)]) == 2  # never overwritten unasked
    assert "exists" in capsys.readouterr().err
    assert main(["qa", "calibrate", str(root / "w"), "--json", "--percentile", "99"]) == 0
    strict = json.loads(capsys.readouterr().out)["suggested"]
    assert strict["render.thresholds.jitter"] >= fragment["render"]["thresholds"]["jitter"]
    assert strict["sync.min_confidence"] <= fragment["sync"]["min_confidence"]  # lower is worse: a lower bar


def test_qa_serve_and_export_pass_over_a_render_record_that_breaks_its_contract(built, tmp_path, capsys):
    """A render record edited by hand (no `sheet`, `flags: 5`) counts as not done (so it reruns, as
    test_stage_api checks): the QA commands list the other clips (it was a KeyError or TypeError traceback)."""
    from vtfset.qa.index import clips_index
    from vtfset.recipe import workspace_view

    root, _ = built
    work = tmp_path / "w"
    shutil.copytree(root / "w", work)
    first, second, *rest = sorted(finished(work, "render"))
    for clip, edit in ((first, lambda result: result.pop("sheet")), (second, lambda result: result.update(flags=5))):
        path = Workspace(work).record_path("render", clip)
        record = json.loads(path.read_text())
        edit(record["result"])
        path.write_text(json.dumps(record))
    assert [entry["clip"] for entry in clips_index(workspace_view(work))] == rest  # what `qa serve` shows
    assert main(["qa", "export", str(work), "--out", str(tmp_path / "export.json")]) == 0
    assert json.loads((tmp_path / "export.json").read_text())["unreviewed"] == rest
    assert "Traceback" not in capsys.readouterr().err


def test_no_command_overwrites_the_decision_log_or_follows_a_link_out_of_the_workspace(built, tmp_path, capsys):
    root, args = built
    work = tmp_path / "w"
    shutil.copytree(root / "w", work)
    clip = sorted(finished(work, "review"))[0]
    log = work / "qa" / "decisions.jsonl"
    log.parent.mkdir(exist_ok=True)
    log.write_text(json.dumps({"clip": clip, "verdict": "reject", "note": "", "time": "2026-12-17T00:00:00Z",
                               "reviewer": "ana"}) + "\n")
    kept = log.read_bytes()
    assert main(["qa", "export", str(work), "--out", str(log)]) == 2  # the export never replaces the log
    assert "inside the workspace" in capsys.readouterr().err and log.read_bytes() == kept
    out = tmp_path / "export.json"
    assert main(["qa", "export", str(work), "--out", str(out)]) == 0
    assert main(["qa", "export", str(work), "--out", str(out)]) == 2  # an existing file needs --force
    assert main(["qa", "export", str(work), "--out", str(out), "--force"]) == 0
    assert json.loads(out.read_text())["rejected"] == [clip]
    # A log that is a link (to a file outside the workspace) or unreadable is an error, never "unreviewed".
    outside = tmp_path / "elsewhere.jsonl"
    log.rename(outside)
    log.symlink_to(outside)
    capsys.readouterr()
    assert main(["qa", "export", str(work)]) == 2
    assert "symbolic link" in capsys.readouterr().err
    assert main(args[:-1] + [str(work)]) == 2  # the review stage refuses the run before any work
    assert "review:" in capsys.readouterr().err
    from vtfset.qa.decisions import DecisionLogError

    with pytest.raises(DecisionLogError, match="symbolic link"):
        append_decision(log, Decision(clip, "accept", "", "2026-12-17T00:00:01Z", "ana"))
    assert outside.read_bytes() == kept  # nothing was written through the link


def test_the_trainer_reads_only_what_the_index_lists_and_vouches_for(built, tmp_path):
    from vtfset.trainer.config import FeatureConfig
    from vtfset.trainer.data import load_clips
    from vtfset.trainer.errors import TrainerError

    root, _ = built
    dataset = tmp_path / "dataset"
    shutil.copytree(dataset_of(root / "w"), dataset)
    features = FeatureConfig()
    index = read_index(dataset)
    assert len(load_clips(dataset, "train", features)) == index["splits"]["train"]["samples"]

    test_shard = next(dataset / s["path"] for s in index["shards"] if s["split"] == "test")
    leaked = dataset / "train" / "train-leaked.tar"
    shutil.copy(test_shard, leaked)  # a test shard copied into train/: never trained on
    with pytest.raises(TrainerError, match="train-leaked.tar: in .* but not in"):
        load_clips(dataset, "train", features)
    leaked.unlink()

    train_shard = next(dataset / s["path"] for s in index["shards"] if s["split"] == "train")
    original = train_shard.read_bytes()
    train_shard.write_bytes(original[:-1] + bytes([original[-1] ^ 1]))  # one flipped bit
    with pytest.raises(TrainerError, match="sha256"):
        load_clips(dataset, "train", features)
    train_shard.write_bytes(original)

    shared = json.loads((dataset / "index.json").read_text())
    shared["splits"]["test"]["subject_ids"].append(shared["splits"]["train"]["subject_ids"][0])
    (dataset / "index.json").write_text(json.dumps(shared))
    with pytest.raises(TrainerError, match="subject-disjoint"):
        load_clips(dataset, "test", features)


def test_a_run_ends_with_its_dataset_table_1_and_the_review_command(built, capsys):
    """Like the demo, a run that built its dataset says where it is, prints Table 1 and names the
    review and training commands (issue 43; a real run ended with only the stage table)."""
    root, args = built
    capsys.readouterr()
    assert main(args) == 0  # everything up to date: the same closing lines
    out = capsys.readouterr().out
    assert f"dataset {dataset_of(root / 'w')}" in out and "| Dataset | Subjects |" in out
    assert f"vtfset qa serve {root / 'w'}" in out and f"vtfset train --shards {root / 'w'}" in out
