"""The track and crop stages on generated real-face videos: frame rates, cuts, crops, audio, and the
awkward inputs of in-the-wild corpora."""

from pathlib import Path

import av
import numpy as np
import pytest

from vtfset.cli import main
from vtfset.face.retinaface import RetinaFace
from vtfset.manifest import Video, write_manifest_csv
from vtfset.media.audio import read_wav, sample_range
from vtfset.media.decode import frames_at_rate, video_origin
from vtfset.media.encode import VideoWriter
from vtfset.synth.astronaut import AstronautVideo, chirp_phase, write_video
from vtfset.recipe import output_path
from vtfset.workspace import Workspace

pytestmark = pytest.mark.slow

RECIPE = """
name = "media-test"
[track]
min_face_px = 64.0
min_clip_s = 1.0
[crop]
preset = "ultrafast"
"""

VIDEOS = {
    "cut": AstronautVideo(seconds=3.0, cut_at=1.5, audio="chirp"),
    "fps25": AstronautVideo(seconds=1.6, fps=25.0, seed=1),
    "fps2997": AstronautVideo(seconds=1.6, fps=30000 / 1001, seed=2),
    "fps5994": AstronautVideo(seconds=1.6, fps=60000 / 1001, seed=3),
    "fps2213": AstronautVideo(seconds=1.6, fps=22.13, seed=4),
    "vfr": AstronautVideo(seconds=1.6, variable_rate=True, seed=5, audio="chirp"),
    "two-faces": AstronautVideo(seconds=1.5, second_face=True, seed=6),
    "phone": AstronautVideo(seconds=1.5, size=(360, 640), rotation=90, seed=7),
    "uhd": AstronautVideo(seconds=1.2, size=(3840, 2160), seed=8),
    "silent": AstronautVideo(seconds=1.5, audio="none"),
    "one-frame": AstronautVideo(seconds=1 / 30),
    "gap": AstronautVideo(seconds=4.0, gap=(1.5, 2.5), seed=9),
    "slides": AstronautVideo(seconds=1.5, fps=4.0, seed=10),
    "short-audio": AstronautVideo(seconds=1.5, audio_seconds=0.5, seed=11),
}
FILE_NAMES = {"fps25": "talk ü 25.mp4"}  # spaces and non-ASCII in a file name
CUT_FRAME = 45


def write_no_face(path: Path, seconds: float = 1.5, fps: int = 30) -> None:
    rng = np.random.default_rng(0)
    base = (rng.random((240, 320, 3)) * 255).astype(np.uint8)
    with VideoWriter(path, 320, 240, fps, crf=23, preset="medium", audio_rate=16000) as video:
        for i in range(int(seconds * fps)):
            video.write(np.roll(base, i, axis=1))
        video.audio(np.zeros(int(seconds * 16000), np.float32))


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("media")
    rows = []
    for vid, spec in VIDEOS.items():
        path = write_video(root / FILE_NAMES.get(vid, f"{vid}.mp4"), spec)
        rows.append(Video(vid, str(path), f"s-{vid}"))
    write_no_face(root / "noface.mp4")
    rows.append(Video("noface", str(root / "noface.mp4"), "s-noface"))
    write_manifest_csv(root / "manifest.csv", rows)
    (root / "recipe.toml").write_text(RECIPE)
    work = root / "work"
    assert main(["run", "--pipeline", str(root / "recipe.toml"), "--manifest", str(root / "manifest.csv"),
                 "--workdir", str(work), "--until", "crop", "--allow-failures"]) == 0
    return Workspace(work), {r.video_id: r for r in rows}


def clips_of(ws: Workspace, vid: str) -> list[dict]:
    return ws.record("track", vid)["result"]["clips"]


def test_every_good_video_gives_clips_with_all_outputs(corpus):
    ws, _ = corpus
    for vid in ("cut", "fps25", "fps2997", "fps5994", "fps2213", "vfr", "two-faces", "phone", "uhd"):
        clips = clips_of(ws, vid)
        assert clips, f"{vid}: no clip"
        for clip in clips:
            n = clip["stop_frame"] - clip["start_frame"]
            with av.open(str(output_path(ws.root, "crop", clip["id"], "video"))) as c:
                s = c.streams.video[0]
                assert (s.width, s.height, s.average_rate) == (512, 512, 30)
                assert sum(1 for _ in c.decode(s)) == n
            with np.load(output_path(ws.root, "crop", clip["id"], "arrays")) as z:
                assert z["transform"].shape == (n, 3, 3) and z["landmarks"].shape == (n, 5, 2)
                assert np.array_equal(z["frame_index"], np.arange(clip["start_frame"], clip["stop_frame"]))
            samples, rate = read_wav(output_path(ws.root, "crop", clip["id"], "audio"))
            g0, g1 = sample_range(clip["start_frame"], clip["stop_frame"], 30.0, 16000)
            assert rate == 16000 and len(samples) == g1 - g0 == round(clip["stop_frame"] * 16000 / 30) - round(
                clip["start_frame"] * 16000 / 30)


@pytest.mark.parametrize("vid", ["fps25", "fps2997", "fps5994", "fps2213", "vfr"])
def test_frame_rates_map_to_30fps_by_time(corpus, vid):
    ws, _ = corpus
    track = ws.record("track", vid)["result"]
    times = VIDEOS[vid].frame_times()
    last_shown_until = times[-1] + (1 / VIDEOS[vid].fps)
    assert abs(track["frames"] - last_shown_until * 30) <= 1.0


def test_grid_picks_the_frame_on_screen_at_each_instant(corpus):
    _, rows = corpus
    path = rows["vfr"].path
    times = VIDEOS["vfr"].frame_times()
    grid = list(frames_at_rate(path, 30.0, video_origin(path)))
    for gf in grid:
        on_screen = times[times <= gf.time + 1e-4].max()
        assert abs(gf.source_time - on_screen) < 1e-4, (gf.index, gf.time)
    middle = list(frames_at_rate(path, 30.0, video_origin(path), first=20, stop=30))
    assert [g.index for g in middle] == list(range(20, 30))
    assert [g.source_time for g in middle] == [g.source_time for g in grid[20:30]]


def test_no_clip_spans_a_cut(corpus):
    ws, _ = corpus
    track = ws.record("track", "cut")["result"]
    assert len(track["cuts"]) == 1 and abs(track["cuts"][0] - CUT_FRAME) <= 1
    cut = track["cuts"][0]
    clips = clips_of(ws, "cut")
    assert len(clips) == 2
    assert all(c["stop_frame"] <= cut or c["start_frame"] >= cut for c in clips)
    assert {t["shot"] for t in track["tracks"]} == {0, 1}


def _crop_frame(video: Path, index: int) -> np.ndarray:
    with av.open(str(video)) as c:
        for i, frame in enumerate(c.decode(video=0)):
            if i == index:
                return frame.to_ndarray(format="rgb24")
    raise IndexError(index)


@pytest.mark.parametrize("vid", ["cut", "fps2213", "phone", "uhd", "two-faces"])
def test_face_is_centred_in_the_crop_at_the_expected_size(corpus, vid):
    ws, _ = corpus
    detector = RetinaFace()
    for clip in clips_of(ws, vid):
        video = output_path(ws.root, "crop", clip["id"], "video")
        n = clip["stop_frame"] - clip["start_frame"]
        for index in (0, n // 2, n - 1):
            faces = detector.detect(_crop_frame(video, index))
            assert faces, f"{clip['id']} frame {index}: no face in the crop"
            box = faces[0].box
            side = faces[0].side
            # DECA's crop: side = 1.25 x face side, centre 0.12 x side below the face centre.
            assert abs(side - 512 / 1.25) < 0.12 * 512 / 1.25, side
            # Within 6% of the crop: the detector's box on a crop differs a little from its box on the source.
            assert abs((box[0] + box[2]) / 2 - 256) < 0.06 * 512
            assert abs((box[1] + box[3]) / 2 - (256 - 0.12 * 512 / 1.25)) < 0.06 * 512


def test_crop_path_is_smooth(corpus):
    ws, _ = corpus
    for clip in clips_of(ws, "fps25") + clips_of(ws, "vfr"):
        with np.load(output_path(ws.root, "crop", clip["id"], "arrays")) as z:
            m = z["transform"]
        scale = m[:, 0, 0]
        centre = -m[:, :2, 2] / scale[:, None]  # the source point that maps to the crop origin
        side = 512 / scale
        jerk = np.abs(np.diff(centre, 2, axis=0)).max() / side.mean()
        assert jerk < 0.01, jerk
        assert np.abs(np.diff(side, 2)).max() / side.mean() < 0.01


@pytest.mark.parametrize("vid", ["cut", "vfr"])
def test_chirp_stays_aligned_with_the_frames(corpus, vid):
    ws, _ = corpus
    for clip in clips_of(ws, vid):
        samples, rate = read_wav(output_path(ws.root, "crop", clip["id"], "audio"))
        start = ws.record("crop", clip["id"])["result"]["start_s"]
        lags = np.arange(-160, 161)  # +-10 ms
        t = start + np.arange(len(samples)) / rate
        core = slice(800, len(samples) - 800)
        score = [np.dot(samples[core], np.sin(chirp_phase(t[core] + lag / rate, VIDEOS[vid].seconds)))
                 for lag in lags]
        best = lags[int(np.argmax(score))]
        assert abs(best) <= 16, f"audio is {best / rate * 1000:.1f} ms off the frames"  # 1 ms


def test_two_faces_keep_the_dominant_speaker(corpus):
    ws, _ = corpus
    track = ws.record("track", "two-faces")["result"]
    assert len(track["tracks"]) == 1 and track["drops"]["tracks"]["not_dominant"] == 1
    assert track["tracks"][0]["mean_side_px"] > 0.3 * 360  # the large face, not the half-size one


def test_rotated_phone_video_is_upright(corpus):
    """The phone video is stored on its side with a display rotation; the crops show the face as
    the player shows it: the crop of the upright picture through the crop's own transform."""
    from vtfset.synth.astronaut import frames
    from vtfset.media.warp import warp

    ws, _ = corpus
    track = ws.record("track", "phone")["result"]
    assert track["size"] == [360, 640]
    clip = clips_of(ws, "phone")[0]
    with np.load(output_path(ws.root, "crop", clip["id"], "arrays")) as z:
        m = z["transform"][0]
    upright = dict(frames(VIDEOS["phone"]))
    source = list(upright.values())[clip["start_frame"]]
    with av.open(str(output_path(ws.root, "crop", clip["id"], "video"))) as c:
        crop = next(c.decode(video=0)).to_ndarray(format="rgb24").astype(np.float64)
    expected = warp(source, m, 512, "linear").astype(np.float64)
    sideways = warp(np.ascontiguousarray(np.rot90(source, k=-1)), m, 512, "linear").astype(np.float64)
    assert np.abs(crop - expected).mean() < 6  # H.264's loss
    assert np.abs(crop - sideways).mean() > 4 * np.abs(crop - expected).mean()


def test_awkward_inputs_are_recorded_with_reasons(corpus):
    ws, _ = corpus
    silent = ws.failure("track", "silent")
    assert silent["reason"] == "no_audio" and "silent.mp4" in silent["message"]
    one = ws.record("track", "one-frame")["result"]
    assert one["frames"] == 1 and one["clips"] == [] and sum(one["drops"]["frames"].values()) == 1
    noface = ws.record("track", "noface")["result"]
    assert noface["clips"] == [] and noface["drops"]["frames"] == {"no_face": noface["frames"]}


def test_a_gap_in_the_timestamps_ends_clips_and_its_frames_are_counted(corpus):
    ws, _ = corpus
    track = ws.record("track", "gap")["result"]
    # The last frame before the hole is repeated for media.max_repeat_s (15 grid frames), then the
    # grid frames up to 2.5 s are in the hole: about 15 (one either way by timestamp rounding).
    assert 14 <= track["gap_frames"] <= 16 and track["drops"]["frames"]["timestamp_gap"] == track["gap_frames"]
    assert all(c["stop_frame"] <= 61 or c["start_frame"] >= 74 for c in track["clips"])
    assert len(track["clips"]) == 2  # one clip each side of the hole


@pytest.mark.parametrize("vid, reason", [("slides", "mostly_repeated"), ("short-audio", "mostly_padded_audio")])
def test_a_clip_of_mostly_repeated_frames_or_padded_audio_is_dropped(corpus, vid, reason):
    ws, _ = corpus
    (clip,) = clips_of(ws, vid)
    failure = ws.failure("crop", clip["id"])
    assert failure["reason"] == reason and "media.max_" in failure["message"]
