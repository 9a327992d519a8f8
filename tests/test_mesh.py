"""The mesh and agree stages on a small synthetic corpus (vtfset synth: a talking stand-in head whose
jaw follows its audio, 70 ms late by design), with the same video's audio 200 ms late, 200 ms early,
replaced by another utterance's, and under a still photograph of its first frame: the injected
defects the sync flags must catch."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sync_fixtures import replaced, shifted, still
from vtfset.cli import main
from vtfset.recipe import PipelineConfig
from vtfset.face.mesh import MODEL_ENV, FaceMesh, MeshUnavailable
from vtfset.geometry import apply_transforms
from vtfset.manifest import Video, write_manifest_csv
from vtfset.pose import euler_degrees, jaw_degrees
from vtfset.runner import Budget, ConfigView, Result, StageRefused
from vtfset.stages import agree, crop, encode, mesh, smooth
from vtfset.synth.corpus import CorpusConfig, write_corpus
from vtfset.synth.truth import load_truth
from vtfset.workspace import Workspace

pytestmark = pytest.mark.slow  # runs the media stages on generated videos

RECIPE = """
name = "mesh-test"
[track]
min_face_px = 40.0
min_clip_s = 1.0
[crop]
preset = "ultrafast"
[sync]
model = "synthetic"  # and its thresholds, as pipelines/demo.toml
min_correlation = 0.45
min_confidence = 1.5
action = "{action}"
"""
FPS = 30.0
A, B = "synth-s001-u01", "synth-s001-u02"
CROP, MESH = crop.OUTPUTS["arrays"].name, mesh.OUTPUTS["mesh"].name


def _run(root: Path, action: str, until: str) -> int:
    (root / "recipe.toml").write_text(RECIPE.format(action=action))
    return main(["run", "--pipeline", str(root / "recipe.toml"), "--manifest", str(root / "manifest.csv"),
                 "--workdir", str(root / "work"), "--until", until, "--allow-failures"])


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("mesh")
    # Seed 44: A's head turns and nods (truth yaw std 6.9 degrees, pitch 4.3) and B's barely turns
    # (yaw 1.9), as the tests below need.
    write_corpus(root / "synth", CorpusConfig(subjects=1, utterances=2, size=(320, 180), seconds=(2.0, 2.2),
                                              seed=44))
    videos = root / "synth" / "videos"
    shifted(videos / f"{A}.mp4", 0.2, root / "shifted.mp4")
    shifted(videos / f"{A}.mp4", -0.2, root / "early.mp4")
    still(videos / f"{A}.mp4", root / "still.mp4")
    replaced(videos / f"{A}.mp4", videos / f"{B}.mp4", root / "replaced.mp4")
    rows = [Video(A, str(videos / f"{A}.mp4"), "s1"), Video(B, str(videos / f"{B}.mp4"), "s1"),
            Video("shifted", str(root / "shifted.mp4"), "s2"), Video("replaced", str(root / "replaced.mp4"), "s3"),
            Video("early", str(root / "early.mp4"), "s5"), Video("still", str(root / "still.mp4"), "s6"),
            Video("short", str(videos / f"{A}.mp4"), "s4", start=0.0, end=0.6)]  # shorter than a clip
    write_manifest_csv(root / "manifest.csv", rows)
    assert _run(root, "keep", "agree") == 0
    return root, Workspace(root / "work")


def _clip(ws: Workspace, video: str) -> str:
    clips = ws.record("track", video)["result"]["clips"]
    assert len(clips) == 1, clips
    return clips[0]["id"]


def _result(ws: Workspace, stage: str, video: str) -> dict:
    return ws.record(stage, _clip(ws, video))["result"]


def _arrays(ws: Workspace, stage: str, video: str, name: str) -> dict:
    with np.load(ws.item_dir(stage, _clip(ws, video)) / name) as z:
        return {k: z[k] for k in z.files}


def test_dense_landmarks_for_every_frame_and_the_detected_mask(corpus):
    _, ws = corpus
    m = _arrays(ws, "mesh", A, MESH)
    c = _arrays(ws, "crop", A, CROP)
    n = len(c["frame_index"])
    assert m["landmarks"].shape == (n, 468, 3) and m["mouth"].shape == (n,) and m["head_angles"].shape == (n, 3)
    assert m["measured"].all() and m["presence"].min() > 0.9
    # The detector ran on every 5th frame (track.detect_stride): those are the measured ones.
    assert c["detected"].dtype == bool and 0.15 < c["detected"].mean() < 0.3
    record = _result(ws, "mesh", A)
    assert record["measured_share"] == 1.0 and record["mesh_ms_per_frame"] > 0


def test_the_mesh_lands_on_the_face(corpus):
    root, ws = corpus
    truth, _ = load_truth(root / "synth" / "truth" / f"{A}.npz")
    c = _arrays(ws, "crop", A, CROP)
    points = _arrays(ws, "mesh", A, MESH)["landmarks"]
    # The head model's own five points, projected by the renderer, mapped into the crop.
    expected = apply_transforms(c["transform"], truth["landmarks5"][c["frame_index"]])
    eyes = np.linalg.norm(expected[:, 1] - expected[:, 0], axis=-1)
    error = np.linalg.norm(mesh.five_from_mesh(points) - expected, axis=-1).mean(1) / eyes
    assert np.median(error) < 0.2, np.median(error)


def test_the_mouth_and_head_pose_follow_the_ground_truth(corpus):
    root, ws = corpus
    for video, min_r in ((A, 0.8), (B, 0.6)):
        truth, _ = load_truth(root / "synth" / "truth" / f"{video}.npz")
        frames = _arrays(ws, "crop", video, CROP)["frame_index"]
        m = _arrays(ws, "mesh", video, MESH)
        assert np.corrcoef(m["mouth"], jaw_degrees(truth["pose"][frames]))[0, 1] > min_r
    truth, _ = load_truth(root / "synth" / "truth" / f"{A}.npz")
    angles = _arrays(ws, "mesh", A, MESH)["head_angles"]
    true = euler_degrees(truth["pose"][_arrays(ws, "crop", A, CROP)["frame_index"], :3])
    assert np.corrcoef(angles[:, 1], true[:, 1])[0, 1] > 0.9  # yaw
    assert np.corrcoef(angles[:, 0], true[:, 0])[0, 1] > 0.6  # pitch: the mesh's depth is noisier


def test_in_sync_shifted_and_replaced_audio(corpus):
    _, ws = corpus
    ok, late, other = (_result(ws, "mesh", v)["sync"] for v in (A, "shifted", "replaced"))
    # The synthetic sync model learned the corpus's own alignment (its mouth 70 ms after the sound) as
    # in sync, so an in-sync clip reads within a frame of 0 (issue 23's figure).
    assert ok["flag"] is None and abs(ok["lag_frames"]) < 1.0, ok
    assert late["flag"] == "av_offset", late
    assert abs((ok["lag_frames"] - late["lag_frames"]) - 0.2 * FPS) < 1.0, (ok, late)  # within one frame
    assert other["flag"] == "no_av_sync", other
    early, photo = (_result(ws, "mesh", v)["sync"] for v in ("early", "still"))
    assert early["flag"] == "av_offset" and abs((early["lag_frames"] - ok["lag_frames"]) - 0.2 * FPS) < 1.0, early
    assert photo["flag"] == "no_av_sync", photo  # a photograph over speech
    assert _result(ws, "mesh", "replaced")["flags"] == ["no_av_sync"]


def test_the_encoder_agrees_with_the_mesh_on_its_own_renders(corpus):
    _, ws = corpus
    figures = _result(ws, "agree", A)
    assert figures["jaw"] > 0.7 and figures["yaw"] > 0.9 and figures["flags"] == [], figures
    quiet = _result(ws, "agree", B)  # a still head: the pose is not judged on it
    assert quiet["yaw"] is None and quiet["yaw_spread_deg"] < 3.0


def test_a_frozen_jaw_is_flagged(corpus, tmp_path):
    _, ws = corpus
    clip = _clip(ws, A)
    smooth_dir = tmp_path / "smooth"
    smooth_dir.mkdir()
    with np.load(ws.item_dir("smooth", clip) / smooth.OUTPUTS["coefficients"].name) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["pose"][:, 3:] = arrays["pose"][:1, 3:] + np.random.default_rng(0).normal(0, 1e-3, arrays["pose"][:, 3:].shape)
    arrays["pose"][:, 1] = -arrays["pose"][:, 1]  # and yaw the wrong way round
    np.savez(smooth_dir / smooth.OUTPUTS["coefficients"].name, **arrays)
    inputs = {"mesh": Result(ws.item_dir("mesh", clip), {}, mesh.OUTPUTS),
              "encode": Result(ws.item_dir("encode", clip), {}, encode.OUTPUTS),
              "smooth": Result(smooth_dir, {}, smooth.OUTPUTS)}
    out = tmp_path / "out"
    out.mkdir()
    figures = agree.run(None, inputs, ConfigView(PipelineConfig(), ("agree",)), out, Budget(1, False))
    assert figures["jaw"] < 0.5 and figures["yaw"] < 0
    assert figures["flags"] == [agree.JAW.name, agree.POSE[0].name]
    # The encoder's own figures stand beside the shipped motion's: it did follow the mouth.
    assert figures["encoder"]["jaw"] > 0.5 and figures["encoder"]["yaw"] > 0.5, figures
    assert json.loads((out / "agreement.json").read_text())["flags"] == figures["flags"]


def test_a_missing_model_says_how_to_get_it(tmp_path, monkeypatch):
    monkeypatch.setenv(MODEL_ENV, str(tmp_path / "nowhere.tflite"))
    with pytest.raises(MeshUnavailable, match="make setup"):
        FaceMesh()
    mesh._mesh.cache_clear()
    try:
        with pytest.raises(StageRefused, match="nowhere.tflite"):
            mesh.prepare(ConfigView(PipelineConfig(), ("mesh",)), tmp_path)
    finally:
        mesh._mesh.cache_clear()


def test_status_counts_a_video_without_clips_and_why(corpus, capsys):
    root, ws = corpus
    assert ws.record("track", "short")["result"]["clips"] == []
    capsys.readouterr()
    assert main(["status", str(root / "work"), "--json"]) == 0
    track = json.loads(capsys.readouterr().out)["stages"]["track"]
    assert track["done"] == 7 and track["empty"] == 1 and track["empty_reasons"] == [["no_clips: short_run", 1]]
    assert main(["status", str(root / "work")]) == 0
    assert "1 done with nothing to show: no_clips: short_run" in capsys.readouterr().out


def test_drop_turns_flags_into_failures_with_reasons(corpus):
    root, ws = corpus
    assert _run(root, "drop", "mesh") == 0
    failed = {p.stem: json.loads(p.read_text())["reason"] for p in (root / "work" / "mesh" / "_failed").glob("*.json")}
    assert failed == {_clip(ws, "shifted"): "av_offset", _clip(ws, "replaced"): "no_av_sync",
                      _clip(ws, "early"): "av_offset", _clip(ws, "still"): "no_av_sync"}


def test_dataset_stats_carry_the_sync_and_agreement_medians():
    from vtfset.dataset.stats import TABLE1_COLUMNS, _checks, to_markdown

    meta = {"sync": {"lag_s": 0.064, "correlation": 0.58}, "agreement": {"jaw": 0.87, "yaw": 0.97, "pitch": None}}
    assert _checks(meta) == {"sync_lag_ms": 64.0, "sync_correlation": 0.58, "encoder_jaw_r": 0.87,
                             "encoder_yaw_r": 0.97, "encoder_pitch_r": None}
    assert set(_checks({}).values()) == {None}  # a sample from before the mesh stage
    stats = {"table1": {c: 0 for c in TABLE1_COLUMNS},
             "splits": {}, "qa": {"verdicts": {}, "flags": {}}, "histograms": {},
             "checks": {"sync_lag_ms_median": 64.0, "encoder_jaw_r_median": 0.87, "encoder_pitch_r_median": None}}
    assert "sync_lag_ms 64, encoder_jaw_r 0.87." in to_markdown(stats)


def test_qa_calibrate_on_a_workspace_without_renders_is_one_line(corpus, capsys):
    root, _ = corpus
    capsys.readouterr()
    assert main(["qa", "calibrate", str(root / "work")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no rendered clips" in err, err
