"""The crop follows hand-held camera shake and still glides on steady footage (vtfset/media/motion.py):
the astronaut video with and without a shake of up to 15 px a frame at 640x360 (30 px at 720p)."""

from __future__ import annotations


import cv2
import numpy as np
import pytest

from shake_fixtures import write_shaky
from vtfset.cli import main
from vtfset.geometry import apply_transforms
from vtfset.manifest import Video, write_manifest_csv
from vtfset.media.motion import CameraMotion, follow_smooth, off_line
from vtfset.qa.defects import shake_path
from vtfset.stages import crop
from vtfset.synth.astronaut import AstronautVideo
from vtfset.workspace import Workspace

pytestmark = pytest.mark.slow  # runs the media stages on generated videos

SPEC = AstronautVideo(seconds=2.0, size=(640, 360))
RECIPE = """
name = "shake-{name}"
[track]
min_clip_s = 1.0
min_face_px = 64.0
follow_camera = {follow_camera}
[crop]
preset = "ultrafast"
follow = {follow}
"""


@pytest.fixture(scope="module")
def shaken(tmp_path_factory):
    root = tmp_path_factory.mktemp("shake")
    n = len(SPEC.frame_times())
    truth = {"shaky": write_shaky(root / "shaky.mp4", SPEC, shake_path(n, 0, 3.0, 11.0, 15.0)),
             "steady": write_shaky(root / "steady.mp4", SPEC, None)}
    write_manifest_csv(root / "manifest.csv", [Video(v, str(root / f"{v}.mp4"), v) for v in truth])
    runs = {}
    for name, follow_camera, follow in (("before", "false", 0.0), ("after", "true", 0.012)):
        (root / f"{name}.toml").write_text(RECIPE.format(name=name, follow_camera=follow_camera, follow=follow))
        assert main(["run", "--pipeline", str(root / f"{name}.toml"), "--manifest", str(root / "manifest.csv"),
                     "--workdir", str(root / name), "--until", "crop"]) == 0
        runs[name] = Workspace(root / name)
    return truth, runs


def _figures(ws: Workspace, video: str, truth: np.ndarray) -> tuple[float, float]:
    """Median motion of the true face centre inside the crop (crop px a frame), and the crop's own
    jitter (median second difference of where a fixed source point lands, crop px)."""
    (clip,) = ws.record("track", video)["result"]["clips"]
    with np.load(ws.item_dir("crop", clip["id"]) / crop.OUTPUTS["arrays"].name) as z:
        m, frames = z["transform"], z["frame_index"]
    inside = apply_transforms(m, truth[frames][:, None, :])[:, 0]
    fixed = apply_transforms(m, np.full((len(m), 1, 2), [SPEC.size[0] / 2, SPEC.size[1] / 2]))[:, 0]
    return (float(np.median(np.linalg.norm(np.diff(inside, axis=0), axis=1))),
            float(np.median(np.linalg.norm(np.diff(fixed, 2, axis=0), axis=1))))


def test_the_crop_follows_shake(shaken):
    truth, runs = shaken
    before, _ = _figures(runs["before"], "shaky", truth["shaky"])
    after, _ = _figures(runs["after"], "shaky", truth["shaky"])
    assert before > 5.0, before  # the fixture does shake the face about inside a plain-smoothed crop
    assert after <= 3.0, (before, after)


def test_steady_footage_is_no_shakier(shaken):
    truth, runs = shaken
    motion_before, jitter_before = _figures(runs["before"], "steady", truth["steady"])
    motion_after, jitter_after = _figures(runs["after"], "steady", truth["steady"])
    assert motion_after <= motion_before * 1.1 + 0.05, (motion_before, motion_after)
    assert jitter_after <= jitter_before * 1.1 + 0.02, (jitter_before, jitter_after)


def test_camera_motion_measures_a_translation():
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.integers(0, 255, (180, 320, 3), dtype=np.uint8), (5, 5), 0)
    camera = CameraMotion()
    assert camera.update(image) == (0.0, 0.0)
    moved = cv2.warpAffine(image, np.float32([[1, 0, 9], [0, 1, -4]]), (320, 180), borderMode=cv2.BORDER_REPLICATE)
    dx, dy = camera.update(moved)
    assert abs(dx - 9) < 1.0 and abs(dy + 4) < 1.0


def test_off_line_is_zero_at_the_anchors_and_on_a_straight_path():
    path = np.stack([np.arange(10.0), np.zeros(10)], 1)
    anchors = np.zeros(10, bool)
    anchors[[0, 5, 9]] = True
    assert np.allclose(off_line(path, anchors), 0)
    path[2, 1] = 7.0
    off = off_line(path, anchors)
    assert off[2, 1] == 7.0 and np.allclose(off[anchors], 0)


def test_follow_smooth_keeps_a_jerky_path_and_smooths_a_noisy_one():
    rng = np.random.default_rng(1)
    n = 90
    steady = np.stack([200 + rng.normal(0, 0.5, n), 150 + rng.normal(0, 0.5, n), np.full(n, 300.0)], 1)
    shaky = steady.copy()
    shaky[:, :2] += np.cumsum(rng.normal(0, 8, (n, 2)), 0) - np.cumsum(rng.normal(0, 8, (n, 2)), 0).mean(0)
    assert (follow_smooth(steady, 6.0, 0.012)[:, 0] - 200).std() < 0.15  # the 0.5 px noise smoothed away
    kept = follow_smooth(shaky, 6.0, 0.012)
    assert np.abs(kept - shaky)[:, :2].mean() < 0.2 * np.abs(follow_smooth(shaky, 6.0, 0.0) - shaky)[:, :2].mean()
