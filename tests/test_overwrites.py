"""No accidental overwrite (issue 26's second class): commands that write refuse a target they did
not create, and files we write stay one value each."""

from __future__ import annotations

import shutil

import pytest

from vtfset.cli import main
from vtfset.packs import load_pack, write_pack
from vtfset.heads.standin import ASSET_DIR


def test_a_pack_name_with_quotes_and_backslashes_round_trips_through_pack_toml(tmp_path):
    shutil.copy(ASSET_DIR / "standin_detail_v1.onnx", tmp_path / "detail.onnx")
    name = 'my "best" pack \\ v2\nsecond line'
    write_pack(tmp_path, "standin", name, '1"0', {"detail_decoder": "detail.onnx"})
    pack = load_pack(tmp_path, need=("detail_decoder",))
    assert pack.name == name and pack.version == '1"0'
    assert not (tmp_path / "pack.toml.partial").exists()


def test_synth_refuses_before_rendering_what_its_truth_shards_cannot_be(tmp_path, capsys):
    stale = tmp_path / "old-shards"
    (stale / "train").mkdir(parents=True)
    (stale / "train" / "train-000000.tar").write_bytes(b"an older corpus's shard")
    args = ["synth", "--out", str(tmp_path / "corpus"), "--subjects", "3", "--utterances", "1"]
    assert main(args + ["--truth-shards", str(stale)]) == 2
    assert "not an empty folder" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path / "corpus"), "--subjects", "2", "--utterances", "1",
                 "--truth-shards", str(tmp_path / "new")]) == 2
    err = capsys.readouterr().err
    assert "would be empty" in err and "--split" in err
    assert not (tmp_path / "corpus").exists(), "nothing may be rendered before the refusal"


@pytest.mark.parametrize("out", ["speech.npz", "speech.wav", "speech"])
def test_animate_refuses_an_output_that_is_not_a_video(tmp_path, capsys, out):
    assert main(["animate", "--run", str(tmp_path / "run"), "--audio", str(tmp_path / "a.wav"),
                 "--out", str(tmp_path / out)]) == 2
    assert "expected a video file name" in capsys.readouterr().err


def test_animate_refuses_to_replace_an_existing_video_or_its_coefficients(tmp_path, capsys):
    (tmp_path / "speech.npz").write_bytes(b"coefficients from an earlier run")
    assert main(["animate", "--run", str(tmp_path / "run"), "--audio", str(tmp_path / "a.wav"),
                 "--out", str(tmp_path / "speech.mp4")]) == 2
    assert "--force" in capsys.readouterr().err
    assert (tmp_path / "speech.npz").read_bytes() == b"coefficients from an earlier run"
