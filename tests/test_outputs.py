"""The output guard (vtfset/cli/outputs.py): a command writes what it owns and nothing else (issue 44)."""

from __future__ import annotations

import json

import pytest

from vtfset.cli import main
from vtfset.cli.outputs import PACKAGE, OutputRefused, check_output


@pytest.fixture
def places(tmp_path):
    """A workspace W (with a decision log), a dataset D inside it as the stats stage makes one, and
    a folder of the user's."""
    work = tmp_path / "W"
    (work / "qa").mkdir(parents=True)
    (work / "workspace.json").write_text(json.dumps({"config": {}}))
    (work / "qa" / "decisions.jsonl").write_text('{"clip": "c", "verdict": "reject"}\n')
    dataset = work / "stats" / "dataset"
    (dataset / "train").mkdir(parents=True)
    (dataset / "index.json").write_text("{}")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    return work, dataset, mine


def test_an_output_inside_a_workspace_a_dataset_or_the_package_is_refused(places):
    work, dataset, mine = places
    for target, words in ((work / "qa" / "decisions.jsonl", "inside the workspace"),
                          (dataset / "index.json", "inside the dataset"),
                          (dataset / "train" / "run", "inside the dataset"),
                          (PACKAGE / "assets" / "pack.toml", "inside the installed vtfset package")):
        with pytest.raises(OutputRefused, match=words):
            check_output(target, force=True)
    with pytest.raises(OutputRefused, match="inside the dataset"):  # a training run never goes into the dataset
        check_output(dataset / "train" / "run", folder=True, in_workspace=True)
    assert check_output(work / "train" / "tiny", folder=True, in_workspace=True) == work / "train" / "tiny"
    default = work / "qa" / "export.json"
    assert check_output(default, owned=(default,)) == default  # the command's own file


def test_a_symlink_cannot_carry_an_output_into_a_workspace(places, tmp_path):
    work, _, _ = places
    link = tmp_path / "innocent"
    link.symlink_to(work / "qa")
    with pytest.raises(OutputRefused, match="inside the workspace"):
        check_output(link / "decisions.jsonl", force=True)


def test_an_existing_file_or_a_non_empty_folder_needs_force(places):
    _, _, mine = places
    with pytest.raises(OutputRefused, match="exists; choose another --out, or --force"):
        check_output(mine / "notes.txt")
    with pytest.raises(OutputRefused, match="a non-empty folder"):
        check_output(mine, folder=True)
    assert check_output(mine / "notes.txt", force=True) == mine / "notes.txt"
    assert check_output(mine / "new", folder=True) == mine / "new"


def test_the_commands_refuse_before_writing(places, capsys):
    work, dataset, mine = places
    log = (work / "qa" / "decisions.jsonl").read_bytes()
    assert main(["qa", "calibrate", str(work), "--out", str(work / "qa" / "decisions.jsonl"), "--force"]) == 2
    assert "inside the workspace" in capsys.readouterr().err
    assert (work / "qa" / "decisions.jsonl").read_bytes() == log  # the decision log survives
    assert main(["train", "--shards", str(dataset), "--out", str(mine)]) == 2  # a folder that is not a run
    assert "a non-empty folder" in capsys.readouterr().err and (mine / "notes.txt").read_text() == "keep me"
    assert main(["train", "--shards", str(dataset), "--out", str(dataset / "train")]) == 2
    assert "inside the dataset" in capsys.readouterr().err
    (mine.parent / "frozen").mkdir()
    (mine.parent / "frozen" / "v.mp4").write_bytes(b"someone's video")
    assert main(["qa", "defects", "--manifest", str(mine / "m.csv"), "--out", str(mine.parent), "--kind", "frozen"]) == 2
    assert "a non-empty folder" in capsys.readouterr().err
    assert (mine.parent / "frozen" / "v.mp4").read_bytes() == b"someone's video"
