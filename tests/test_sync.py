"""vtfset.media.sync: the lips' shape, the learned CCA and the judgement of its curve, on signals
built here (the mesh stage's tests run it on synthetic videos; docs/qa-guide.md on real ones)."""

from types import SimpleNamespace

import numpy as np
import pytest

from vtfset.config import SyncConfig
from vtfset.face.mesh import LIP_SHAPE, lip_shape
from vtfset.media import sync
from vtfset.media.sync import (NO_SYNC, OFFSET, Features, SyncModel, SyncModelError, envelope, judge, standardise,
                               sync_curve, train, with_context)
from vtfset.media.sync_training import shifted

FPS = 30.0


def config(**overrides) -> SimpleNamespace:
    return SimpleNamespace(**{**SyncConfig().__dict__, **overrides})


def talking(frames: int, late: int, seed: int):
    """Audio features (with context, as clip_features makes them) and lips that follow one hidden
    articulation `late` frames after the sound, each side through its own linear mix plus noise."""
    rng = np.random.default_rng(seed)
    f = Features()
    hidden = standardise(np.cumsum(rng.normal(size=(frames + 40, 2)), axis=0), 30)
    sound = hidden[20:20 + frames] @ rng.normal(size=(2, f.n_mels + 2)) + rng.normal(0, 1.0, (frames, f.n_mels + 2))
    mouth = hidden[20 - late:20 - late + frames] @ rng.normal(size=(2, len(LIP_SHAPE)))
    mouth += rng.normal(0, 0.5, mouth.shape)
    return with_context(standardise(sound, 30), f.context), standardise(mouth, 30)


@pytest.fixture(scope="module")
def model():
    # One fixed mixing for every clip, as one law of speech for every speaker.
    clips = []
    for seed in range(6):
        a, v = talking(300, 0, seed=100)
        clips.append((a, v))
    return train(clips, Features())


def test_the_learned_model_finds_a_known_lag(model):
    audio, lips = talking(300, 0, seed=100)
    for late in (0, 3, -4, 6):
        lags, curve = sync_curve(model, audio, np.roll(lips, late, axis=0), 15, 30)
        result = judge(lags, curve, FPS, config(max_offset_s=1.0))
        assert abs(result.lag_frames - late) <= 0.5 and result.flag is None, (late, result)
    assert len(lags) == len(curve) == 31


def test_judge_flags_offsets_flat_curves_and_edges():
    lags = np.arange(-15, 16)
    peaked = 0.05 * np.cos(lags)
    peaked[15 + 6] = 0.5  # 200 ms late
    offset = judge(lags, peaked, FPS, config())
    assert offset.flag == OFFSET and abs(offset.lag_s - 0.2) < 1 / FPS and "+200 ms" in offset.message
    flat = 0.2 + 0.05 * np.cos(lags)
    assert judge(lags, flat, FPS, config()).flag == NO_SYNC  # its maximum is no peak
    edge = np.linspace(0.0, 0.6, len(lags))
    result = judge(lags, edge, FPS, config(min_correlation=-1.0, min_confidence=0.0))
    assert result.flag == NO_SYNC and "edge" in result.message
    nothing = judge(lags, np.full(len(lags), np.nan), FPS, config())
    assert nothing.flag == NO_SYNC and "too short" in nothing.message and nothing.record()["lag_s"] is None


def test_lip_shape_ignores_where_the_face_is_and_how_big_but_sees_the_mouth_open():
    rng = np.random.default_rng(0)
    face = rng.normal(0, 30, (1, 468, 3))
    turn = np.radians(25)
    rot = np.array([[np.cos(turn), -np.sin(turn), 0], [np.sin(turn), np.cos(turn), 0], [0, 0, 1]])
    moved = face @ rot.T * 2.5 + np.array([100.0, -40.0, 7.0])
    np.testing.assert_allclose(lip_shape(moved), lip_shape(face), atol=1e-9)
    opened = face.copy()
    opened[0, 14, 1] += 10.0  # the lower inner lip, down the face (y grows downwards on screen)
    assert lip_shape(opened)[0, LIP_SHAPE.index("inner_height")] > lip_shape(face)[0, LIP_SHAPE.index("inner_height")]


def test_shifted_audio_is_late_or_early_and_keeps_its_length():
    x = np.arange(10, dtype=np.float32) + 1
    np.testing.assert_array_equal(shifted(x, 10, 0.2), [0, 0, 1, 2, 3, 4, 5, 6, 7, 8])
    np.testing.assert_array_equal(shifted(x, 10, -0.2), [3, 4, 5, 6, 7, 8, 9, 10, 0, 0])


def test_models_save_load_and_refuse_damage(model, tmp_path, monkeypatch):
    path = tmp_path / "model.npz"
    model.save(path)
    again = SyncModel.load(str(path))
    np.testing.assert_array_equal(again.audio, model.audio)
    assert again.features == model.features
    with pytest.raises(SyncModelError, match="no sync model file"):
        SyncModel.load(str(tmp_path / "missing.npz"))
    (tmp_path / "junk.npz").write_bytes(b"not a model")
    with pytest.raises(SyncModelError, match="not a sync model"):
        SyncModel.load(str(tmp_path / "junk.npz"))
    # A bundled model whose bytes changed is refused rather than used.
    monkeypatch.setitem(sync.BUNDLED, "real", (path, "0" * 64))
    with pytest.raises(SyncModelError, match="checksum"):
        SyncModel.load("real")


def test_the_bundled_models_load():
    for name in sync.BUNDLED:
        model = SyncModel.load(name)
        assert model.info["clips"] and model.audio.shape[1] == len(model.weights)


def test_envelope_is_log_rms_around_each_time():
    rate = 16000
    samples = np.concatenate([np.zeros(rate), np.full(rate, 0.1)]).astype(np.float32)
    env = envelope(samples, rate, np.array([0.5, 1.5]), 0.04)
    assert env[1] == pytest.approx(np.log10(0.1), abs=1e-3) and env[0] < -3.9
