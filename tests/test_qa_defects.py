"""The picture flags on injected defects (vtfset/qa/defects.py): a talking-head video of a real face
(scikit-image's astronaut photograph, panned and zoomed as a camera would) and its copies with the
face blurred, the picture frozen for half a second, a hand-held camera's shake, a second face beside
the speaker and the mouth covered. Each copy must raise its own flag, and the clean video none; the
same defects on the real calibration clips are docs/qa-guide.md's table. (The photograph's mouth
does not move with its tone, so every clip here has no sync: the sync flags are test_mesh.py's.)"""

from __future__ import annotations


import pytest

from vtfset.cli import main
from vtfset.manifest import Video, write_manifest_csv
from vtfset.qa.defects import FROZEN_AT, inject, read_video, write_video
from vtfset.stages import crop, mesh, track
from vtfset.synth.astronaut import AstronautVideo
from vtfset.synth.astronaut import write_video as write_astronaut
from vtfset.workspace import Workspace

pytestmark = pytest.mark.slow  # runs the track, crop and mesh stages on generated videos

PICTURE_DEFECTS = {"blur": crop.BLURRED.name, "frozen": crop.FROZEN.name, "shake": track.CAMERA_SHAKE.name,
                   "second_face": track.SECOND_FACE.name, "occluded_mouth": mesh.OCCLUDED.name}
PICTURE_FLAGS = set(PICTURE_DEFECTS.values())
RECIPE = """
name = "defects-test"
[crop]
preset = "ultrafast"
"""


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("defects")
    clean = write_astronaut(root / "clean.mp4", AstronautVideo(seconds=6.0, seed=3))
    source = read_video(clean)
    rows = [Video("clean", str(clean), "s0")]
    for i, kind in enumerate(PICTURE_DEFECTS):
        write_video(root / f"{kind}.mp4", inject(source, kind, seed=i))
        rows.append(Video(kind, str(root / f"{kind}.mp4"), f"s{i + 1}"))
    write_manifest_csv(root / "manifest.csv", rows)
    (root / "recipe.toml").write_text(RECIPE)
    assert main(["run", "--pipeline", str(root / "recipe.toml"), "--manifest", str(root / "manifest.csv"),
                 "--workdir", str(root / "work"), "--until", "mesh"]) == 0
    return root, Workspace(root / "work")


def _flags(ws: Workspace, video: str) -> list[tuple[dict, list[str]]]:
    """Each clip of the video: its track entry and the picture flags its stages raised."""
    clips = ws.record("track", video)["result"]["clips"]
    assert clips, video
    return [(c, [f for f in c["flags"] + ws.record("crop", c["id"])["result"]["flags"] +
                 ws.record("mesh", c["id"])["result"]["flags"] if f in PICTURE_FLAGS]) for c in clips]


def test_the_clean_video_raises_no_picture_flag(corpus):
    _, ws = corpus
    (clip, raised), = _flags(ws, "clean")
    cropped = ws.record("crop", clip["id"])["result"]
    assert raised == [], (clip, raised)
    assert clip["second_face_share"] == 0.0 and cropped["frozen_s"] < 0.1, (clip, cropped)


@pytest.mark.parametrize("kind", list(PICTURE_DEFECTS))
def test_each_injected_defect_raises_its_flag(corpus, kind):
    root, ws = corpus
    clips = _flags(ws, kind)
    if kind == "frozen":
        # The picture resumes where it would have been; where that jump reads as a cut the video is
        # two clips, and only the one holding the frozen half second is flagged.
        at = int(FROZEN_AT * len(read_video(root / "frozen.mp4").frames))
        holds = [c for c in clips if c[0]["start_frame"] <= at < c[0]["stop_frame"]]
        assert all(c[1] == [] for c in clips if c not in holds), clips
        clips = holds
    (clip, raised), = clips
    assert raised == [PICTURE_DEFECTS[kind]], (kind, clip, raised)


def test_calibrate_reads_a_workspace_run_to_its_crop_stage(corpus, capsys):
    root, ws = corpus
    work = str(root / "work")
    n = sum(len(ws.record("track", v)["result"]["clips"]) for v in ["clean", *PICTURE_DEFECTS])
    assert main(["qa", "calibrate", work]) == 2  # nothing rendered: one line, as before
    assert "--early" in capsys.readouterr().err
    assert main(["qa", "calibrate", work, "--early"]) == 0
    out = capsys.readouterr().out
    for flag in PICTURE_DEFECTS.values():
        assert f"{flag} 1/{n} ({1 / n:.0%})" in out, out


def test_qa_defects_writes_a_manifest_per_defect_and_skips_a_bad_video(corpus, tmp_path, capsys):
    root, _ = corpus
    (tmp_path / "broken.mp4").write_text("not a video")
    write_manifest_csv(tmp_path / "m.csv", [Video("clean", str(root / "clean.mp4"), "s0"),
                                            Video("broken", str(tmp_path / "broken.mp4"), "s1")])
    args = ["qa", "defects", "--manifest", str(tmp_path / "m.csv"), "--out", str(tmp_path / "d"),
            "--kind", "frozen", "--kind", "still"]
    assert main(args) == 1  # one video could not be read: said, skipped, the rest written
    assert "broken: skipped" in capsys.readouterr().out
    for kind in ("frozen", "still"):
        rows = (tmp_path / "d" / kind / "manifest.csv").read_text().splitlines()
        assert len(rows) == 2 and rows[1].startswith("clean,"), rows
        assert len(read_video(tmp_path / "d" / kind / "clean.mp4").frames) == len(read_video(root / "clean.mp4").frames)
    assert main(args) == 2  # never over an existing defect corpus without --force
    assert "--force" in capsys.readouterr().err
    assert main(["qa", "defects", "--manifest", str(tmp_path / "m.csv"), "--out", str(tmp_path / "e"),
                 "--kind", "smudge"]) == 2
