"""The synthetic corpus: speech-like audio, audio-driven motion, videos and truth that agree."""

from __future__ import annotations

import av
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vtfset.cli import main
from vtfset.heads.render import HeadRenderer
from vtfset.heads.standin import EXPRESSION_NAMES, load_standin
from vtfset.manifest import SAFE_ID, load_manifest
from vtfset.synth import motion, speech
from vtfset.synth.corpus import CorpusConfig, write_corpus
from vtfset.synth.truth import PER_FRAME_KEYS, load_truth, rebox_camera, truth_view

SIZE = (192, 112)
SECONDS = 1.2


@pytest.fixture(scope="module", params=[25, 30, 60])
def corpus(request, tmp_path_factory):
    fps = request.param
    out = tmp_path_factory.mktemp(f"synth{fps}")
    config = CorpusConfig(subjects=1, utterances=1, fps=fps, size=SIZE, seconds=(SECONDS, SECONDS), seed=fps)
    manifest = write_corpus(out, config)
    (video,) = load_manifest(manifest)
    truth, meta = load_truth(out / "truth" / f"{video.video_id}.npz")
    return fps, video, truth, meta


def test_speech_loudness_follows_the_plan():
    rng = np.random.default_rng(3)
    config = speech.SpeechConfig()
    plan = speech.plan_utterance(4.0, rng, config)
    audio = speech.synthesise(plan, 4.0, speech.Voice(), rng, config)
    assert len(audio) == 4 * config.sample_rate and np.abs(audio).max() <= 1.0
    window = config.sample_rate // 50  # 20 ms
    rms = np.sqrt((audio[: len(audio) // window * window].reshape(-1, window).astype(np.float64) ** 2).mean(1))
    planned = speech.envelope(plan, (np.arange(len(rms)) + 0.5) * window / config.sample_rate)
    assert np.corrcoef(rms, planned)[0, 1] > 0.8
    # Speech-like rhythm: 3-7 syllables a second, with pauses (silent stretches) between phrases.
    assert 3 * 3.5 <= len(plan) <= 7 * 4.0
    assert (planned == 0).mean() > 0.15


def test_jaw_follows_the_loudness_with_the_documented_lag(corpus):
    fps, _, truth, meta = corpus
    loudness, jaw = truth["loudness"], truth["pose"][:, 3]
    lag = int(round(meta["lag_s"] * fps))
    assert np.corrcoef(loudness[: len(loudness) - lag], jaw[lag:])[0, 1] > 0.6
    correlations = [np.corrcoef(loudness[: len(loudness) - k], jaw[k:])[0, 1] for k in range(0, int(0.2 * fps))]
    assert 0.04 <= int(np.argmax(correlations)) / fps <= 0.11  # the mouth trails the sound by 50-100 ms


def test_head_motion_has_a_natural_amplitude():
    rng = np.random.default_rng(11)
    times = np.arange(0, 20, 1 / 30)
    plan = speech.plan_utterance(20.0, rng)
    track = motion.generate_motion(plan, times, rng, motion.detail_mixing(rng), np.zeros(128))
    pitch, yaw, roll = np.degrees(Rotation.from_rotvec(track.pose[:, :3]).as_euler("xyz")).T
    assert 4 < np.abs(yaw).max() < 22 and np.abs(pitch).max() < 12 and np.abs(roll).max() < 7
    assert np.abs(np.diff(yaw)).max() < 1.5  # smooth: under 45 degrees a second


def test_video_decodes_at_the_requested_rate_and_length(corpus):
    fps, video, truth, meta = corpus
    with av.open(video.path) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264" and container.streams.audio[0].codec_context.name == "aac"
        assert stream.average_rate == fps
        times = [float(frame.time) for frame in container.decode(video=0)]
        assert (stream.width, stream.height) == SIZE
    assert len(times) == len(truth["time"]) == meta["frames"] == round(SECONDS * fps)
    np.testing.assert_allclose(times, truth["time"], atol=1e-6)
    with av.open(video.path) as container:
        samples = sum(frame.samples for frame in container.decode(audio=0))
        assert container.streams.audio[0].rate == 16000
    assert abs(samples / 16000 - SECONDS) < 0.1  # AAC pads its last frame
    assert sorted(truth) == sorted(PER_FRAME_KEYS)
    assert truth["shape"].shape == (len(times), 100) and truth["detail"].shape == (len(times), 128)
    assert truth["light"].shape == (len(times), 27) and truth["cam"].shape == truth["box"].shape == (len(times), 3)


def test_truth_matches_the_rendered_frames(corpus):
    fps, video, truth, meta = corpus
    standin = load_standin()
    head = standin.head
    index = len(truth["time"]) // 2
    with av.open(video.path) as container:
        frame = next(f for i, f in enumerate(container.decode(video=0)) if i == index).to_ndarray(format="rgb24")
    shape, exp, pose = (truth[key][index : index + 1] for key in ("shape", "exp", "pose"))
    vertices = head.vertices(shape, exp, pose)[0]
    view = truth_view(truth["cam"][index], truth["box"][index], SIZE)
    # The stored landmarks are the truth's head projected by the truth's camera.
    np.testing.assert_allclose(view.project(head.landmarks5.locate(vertices[None])[0]), truth["landmarks5"][index],
                               atol=0.05)
    # Re-rendering the truth (without the wrinkles) reproduces the head in the decoded frame.
    albedo = standin.albedo.colours(truth["tex"][index : index + 1])[0]
    with HeadRenderer(head.faces) as renderer:
        rendering = renderer.render(vertices, albedo, truth["light"][index], view)
    inside = rendering.mask == 1.0
    assert inside.mean() > 0.03
    difference = np.abs(frame[inside].astype(float) - rendering.rgb[inside]).mean()
    assert difference < 8  # H.264 at crf 20 on a small frame, plus the wrinkles
    for x, y in truth["landmarks5"][index]:
        assert rendering.mask[int(y), int(x)] > 0.5  # on the head (a turned head puts an eye near its edge)


def test_rebox_camera_keeps_every_projection():
    rng = np.random.default_rng(5)
    points = rng.normal(0, 0.08, (10, 3))
    cam, box, new_box = np.array([7.0, 0.01, 0.02]), np.array([100.0, 20.0, 250.0]), np.array([90.0, 40.0, 180.0])
    before = truth_view(cam, box, (640, 360)).project(points)
    after = truth_view(rebox_camera(cam, box, new_box)[0], new_box, (640, 360)).project(points)
    np.testing.assert_allclose(after, before, atol=1e-9)


@pytest.mark.slow  # renders a corpus
def test_cli_writes_a_manifest_that_the_pipeline_accepts(tmp_path, capsys):
    out = tmp_path / "corpus"
    assert main(["synth", "--out", str(out), "--subjects", "3", "--utterances", "2", "--size", "128x96",
                 "--seconds", "0.6", "0.8"]) == 0
    assert "wrote 6 video(s)" in capsys.readouterr().out
    videos = load_manifest(out / "manifest.csv")
    assert len(videos) == 6 and len({v.subject_id for v in videos}) == 3
    for v in videos:
        assert SAFE_ID.match(v.video_id) and "." not in v.video_id
        assert (out / "truth" / f"{v.video_id}.npz").is_file()
    assert "videos/" in (out / "manifest.csv").read_text()  # paths are relative to the manifest
    assert main(["synth", "--out", str(out), "--size", "640by360"]) == 2


@pytest.mark.slow  # renders a corpus
def test_cli_also_writes_the_truth_as_shards(tmp_path, capsys):
    from vtfset.dataset.reader import iter_samples
    from vtfset.dataset.validate import validate

    out, shards = tmp_path / "corpus", tmp_path / "truth-shards"
    assert main(["synth", "--out", str(out), "--subjects", "3", "--utterances", "1", "--size", "192x112",
                 "--seconds", "1.0", "1.0", "--truth-shards", str(shards)]) == 0
    assert "truth shards" in capsys.readouterr().out
    assert validate(shards) == []
    samples = list(iter_samples(shards))
    assert len(samples) == 3 and {s["json"]["coefficients"] for s in samples} == {"truth"}
    assert len({s["json"]["split"] for s in samples}) == 3  # subject-disjoint: one subject per split


def test_cli_pins_subjects_to_splits_and_reports_frames_while_it_renders(tmp_path, capsys, monkeypatch):
    from vtfset.dataset.reader import iter_samples
    from vtfset.synth import corpus

    monkeypatch.setattr(corpus, "FRAMES_EVERY_S", 0.0)
    out, shards = tmp_path / "corpus", tmp_path / "truth-shards"
    # Two subjects could not fill three splits by ratio; pinned, with val left out, they fill two.
    assert main(["synth", "--out", str(out), "--subjects", "2", "--utterances", "1", "--size", "128x96",
                 "--seconds", "0.3", "0.3", "--split", "0.5", "0", "0.5", "--pin", "synth-s001=test",
                 "--pin", "synth-s002=train", "--truth-shards", str(shards)]) == 0
    printed = capsys.readouterr().out
    assert "synth-s001-u01: 5/9 frames" in printed
    assert {v.subject_id: v.split for v in load_manifest(out / "manifest.csv")} == {"synth-s001": "test",
                                                                                   "synth-s002": "train"}
    assert {s["json"]["subject"]: s["json"]["split"] for s in iter_samples(shards)} == {
        "synth-s001": "test", "synth-s002": "train"}
    for bad in (["--pin", "synth-s009=test"], ["--pin", "synth-s001=dev"],
                ["--pin", "synth-s001=test", "--pin", "synth-s001=val"]):
        assert main(["synth", "--out", str(tmp_path / "other"), "--subjects", "2", *bad]) == 2
        assert "--pin" in capsys.readouterr().err and not (tmp_path / "other").exists()


def test_mouth_shapes_follow_the_speech_sounds():
    """The viseme model: lip components follow the audio (open vowels part the lips, p/b/m press
    them together), and the expression the speech does not drive moves far less than the mouth."""
    rng = np.random.default_rng(5)
    config = speech.SpeechConfig()
    seconds, fps = 30.0, 30
    times = np.arange(int(seconds * fps)) / fps
    plan = speech.plan_utterance(seconds, rng, config)
    audio = speech.synthesise(plan, seconds, speech.Voice(), rng, config)
    track = motion.generate_motion(plan, times, rng, motion.detail_mixing(rng), np.zeros(128))
    lag = int(round(motion.MotionConfig().lag_s * fps))
    hop = config.sample_rate // fps
    rms = np.sqrt((audio[: len(times) * hop].reshape(len(times), hop).astype(np.float64) ** 2).mean(1))
    names = {name: k for k, name in enumerate(EXPRESSION_NAMES)}
    lips = track.exp[lag:, names["lips_part"]]
    assert np.corrcoef(rms[: len(rms) - lag], lips)[0, 1] > 0.5

    # Frames inside a bilabial closure against frames inside a vowel (the face's frames are late
    # by the lag); a plosive's closure is silent until its burst.
    def inside(start, end, shift=0.0):
        return (times - shift >= start) & (times - shift < end)

    closure, vowel, silent = (np.zeros(len(times), bool) for _ in range(3))
    for s in plan:
        vowel |= inside(s.start + 0.03, s.end - 0.03, motion.MotionConfig().lag_s)
        if s.consonant is not None and s.consonant.closure > 0:
            closure |= inside(s.onset + 0.02, s.start, motion.MotionConfig().lag_s)
            if s.consonant.manner == "plosive":
                silent |= inside(s.onset, s.start - config.burst_s - 1 / fps)
    assert closure.sum() > 10 and vowel.sum() > 100 and silent.sum() > 5
    press = track.exp[:, names["lips_press"]]
    assert press[closure].mean() > 0.6 and abs(press[vowel].mean()) < 0.15
    assert rms[silent].mean() < 0.1 * rms[np.roll(vowel, -lag)].mean()

    driven = [names[n] for n in motion.AUDIO_DRIVEN_EXPRESSION]
    others = [k for k in range(track.exp.shape[1]) if k not in driven and k != names["eyes_close"]]
    assert track.exp[:, others].std(0).max() < 0.5 * track.exp[:, driven].std(0).mean()
