"""vtfset.media.sync on signals built here: a syllable-like loudness drives both a noise carrier
(the audio) and a mouth that follows it a known number of frames late."""

from types import SimpleNamespace

import numpy as np
import pytest

from vtfset.config import SyncConfig
from vtfset.media.sync import NO_SYNC, OFFSET, envelope, lagged_correlation, measure

FPS, RATE = 30.0, 16000


def syllables(seconds: float, rng: np.random.Generator) -> np.ndarray:
    """Loudness at the audio rate: bumps of 0.12-0.3 s at 3-6 per second, with pauses."""
    t = np.arange(int(seconds * RATE)) / RATE
    loud = np.zeros_like(t)
    at = 0.1
    while at < seconds:
        length = rng.uniform(0.12, 0.3)
        loud += np.exp(-0.5 * ((t - at - length / 2) / (length / 4)) ** 2) * rng.uniform(0.4, 1.0)
        at += length + rng.choice([rng.uniform(0.02, 0.1), rng.uniform(0.3, 0.6)], p=[0.8, 0.2])
    return loud


def talking(seconds: float, late_frames: float, seed: int = 0, noise: float = 0.05):
    """Audio samples and a per-frame mouth that opens with the loudness, `late_frames` after it."""
    rng = np.random.default_rng(seed)
    loud = syllables(seconds, rng)
    audio = (loud * rng.normal(0, 0.3, len(loud))).astype(np.float32)
    frame_t = np.arange(int(seconds * FPS)) / FPS - late_frames / FPS
    mouth = np.interp(frame_t, np.arange(len(loud)) / RATE, loud, left=0.0) * 0.3
    return audio, mouth + rng.normal(0, noise * mouth.std(), len(mouth))


def config(**overrides) -> SimpleNamespace:
    return SimpleNamespace(**{**SyncConfig().__dict__, **overrides})


@pytest.mark.parametrize("late", [0.0, 2.0, 3.4, -4.0])
def test_the_lag_is_found_within_a_frame(late):
    audio, mouth = talking(6.0, late)
    sync, lags, curve = measure(audio, RATE, mouth, FPS, config(max_offset_s=1.0))
    assert abs(sync.lag_frames - late) < 0.5, (sync, late)
    assert sync.flag is None and sync.correlation > 0.6
    assert len(lags) == len(curve) == 2 * 15 + 1


def test_a_lag_beyond_the_threshold_is_flagged_as_an_offset():
    audio, mouth = talking(6.0, 6.0)  # 200 ms
    sync, _, _ = measure(audio, RATE, mouth, FPS, config())
    assert sync.flag == OFFSET and abs(sync.lag_s - 0.2) < 1 / FPS
    assert "200 ms" in sync.message or "+2" in sync.message


def test_another_utterance_has_no_sync():
    audio, _ = talking(6.0, 0.0, seed=1)
    _, mouth = talking(6.0, 0.0, seed=2)
    sync, _, _ = measure(audio, RATE, mouth, FPS, config())
    assert sync.flag == NO_SYNC, sync


def test_a_lag_outside_the_searched_range_is_not_a_peak():
    audio, mouth = talking(6.0, 16.0)  # 0.53 s, just beyond +-0.5 s: the curve rises to its edge
    sync, _, curve = measure(audio, RATE, mouth, FPS, config(min_correlation=-1.0, min_confidence=0.0))
    assert sync.flag == NO_SYNC and "edge" in sync.message
    audio, mouth = talking(6.0, 30.0)  # 1 s: whatever wiggle peaks, the clip is flagged
    assert measure(audio, RATE, mouth, FPS, config())[0].flag in (NO_SYNC, OFFSET)


def test_too_short_or_constant_clips_say_so():
    sync, _, _ = measure(np.zeros(8000, np.float32), RATE, np.zeros(15), FPS, config())
    assert sync.flag == NO_SYNC and np.isnan(sync.lag_s) and "too short" in sync.message
    assert sync.record()["lag_s"] is None  # JSON has no NaN


def test_unmeasured_frames_are_filled_from_their_neighbours():
    audio, mouth = talking(6.0, 2.0)
    valid = np.ones(len(mouth), bool)
    valid[40:46] = False
    broken = mouth.copy()
    broken[~valid] = 50.0  # garbage where the mesh found no face
    sync, _, _ = measure(audio, RATE, broken, FPS, config(), valid=valid)
    assert abs(sync.lag_frames - 2.0) < 0.5 and sync.correlation > 0.6


def test_envelope_is_log_rms_around_each_time():
    samples = np.concatenate([np.zeros(RATE), np.full(RATE, 0.1)]).astype(np.float32)
    env = envelope(samples, RATE, np.array([0.5, 1.5]), 0.04)
    assert env[1] == pytest.approx(np.log10(0.1), abs=1e-3) and env[0] < -3.9


def test_lagged_correlation_sign_convention():
    x = np.sin(np.arange(100) * 0.7) + np.random.default_rng(0).normal(0, 0.1, 100)
    lags, curve = lagged_correlation(x, np.roll(x, 3), 5, 10)  # mouth[t] = audio[t - 3]: 3 frames late
    assert lags[np.nanargmax(curve)] == 3
