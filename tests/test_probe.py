"""The probe stage on real media made with PyAV, and on files that are not videos."""

import json
import shutil

import av
import numpy as np

from vtfset.cli import main
from vtfset.recipe import finished, recipe_path
from vtfset.stages.probe import probe_file
from vtfset.media.audio import mux_audio
from vtfset.workspace import Workspace

DEMO_RECIPE = str(recipe_path("demo"))


def write_audio_only(path):
    with av.open(str(path), "w") as out:
        mux_audio(out, out.add_stream("aac", rate=16000, layout="mono"), np.zeros(10240, np.float32))


def write_rotated(path, fps=25):
    with av.open(str(path), "w") as out:
        s = out.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
        s.set_display_rotation(90)
        for _ in range(fps):
            for p in s.encode(av.VideoFrame.from_ndarray(np.zeros((48, 64, 3), np.uint8), format="rgb24")):
                out.mux(p)
        for p in s.encode():
            out.mux(p)


def test_probe_reads_media_facts(astronaut_videos):
    facts = probe_file(astronaut_videos[0])
    v = facts["video"]
    assert (v["width"], v["height"], v["codec"]) == (640, 360, "h264")
    assert v["avg_fps"] == 30.0 and v["measured_fps"] == 30.0 and v["frames"] == 30
    assert v["variable_frame_rate"] is False
    assert abs(facts["duration_s"] - 1.0) < 0.05
    assert [(a["codec"], a["sample_rate"], a["channels"]) for a in facts["audio"]] == [("aac", 44100, 1)]


def test_probe_reads_rotation_and_reports_no_audio(tmp_path):
    path = tmp_path / "phone.mp4"
    write_rotated(path)
    facts = probe_file(path)
    assert abs(facts["video"]["rotation"]) == 90 and facts["audio"] == []
    assert facts["video"]["avg_fps"] == 25.0


def test_bad_files_fail_with_reasons_and_good_ones_finish(tmp_path, astronaut_videos, capsys):
    inputs = tmp_path / "in"
    inputs.mkdir()
    good = inputs / "good vidéo 1.mp4"  # spaces and non-ASCII in the name
    shutil.copy(astronaut_videos[0], good)
    (inputs / "empty.mp4").write_bytes(b"")
    (inputs / "notes.mp4").write_text("this is not a video\n")
    data = astronaut_videos[1].read_bytes()
    (inputs / "cut.mp4").write_bytes(data[: len(data) // 2])
    write_audio_only(inputs / "speech.m4a")
    rows = [("good", good.name), ("empty", "empty.mp4"), ("text", "notes.mp4"), ("trunc", "cut.mp4"),
            ("audio", "speech.m4a")]
    manifest = inputs / "manifest.csv"
    manifest.write_text("video_id,path,subject_id\n" + "".join(f"{v},{p},s-{v}\n" for v, p in rows))
    work = tmp_path / "work"

    assert main(["run", "--pipeline", DEMO_RECIPE, "--manifest", str(manifest), "--workdir", str(work),
                 "--until", "probe"]) == 1  # items failed
    ws = Workspace(work)
    assert sorted(finished(work, "probe")) == ["good"]
    reasons = {v: ws.failure("probe", v)["reason"] for v, _ in rows[1:]}
    assert reasons == {"empty": "empty_file", "text": "not_a_video", "trunc": "not_a_video",
                       "audio": "no_video_stream"}
    assert "notes.mp4" in ws.failure("probe", "text")["message"]
    assert ws.record("probe", "good")["result"]["video"]["frames"] == 30

    capsys.readouterr()
    assert main(["status", str(work), "--json"]) == 0
    status = json.loads(capsys.readouterr().out)["stages"]["probe"]
    assert (status["done"], status["failed"], status["pending"]) == (1, 4, 0)
    assert ["not_a_video", 2] in status["failure_reasons"]


def test_status_of_a_folder_that_is_not_a_workspace(tmp_path, capsys):
    assert main(["status", str(tmp_path)]) == 2
    assert "not a vtfset workspace" in capsys.readouterr().err
