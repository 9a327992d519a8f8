"""Audio-visual sync: does the mouth in a clip move with its audio, and how late?

The audio's loudness envelope and the mouth's opening rise and fall together with the syllables of
speech (roughly 3-6 per second), so their cross-correlation over a range of lags peaks at the
offset between them. That is the signal SyncNet-style filters (LRS3, VoxCeleb) learn; measured
here directly:

- envelope: log RMS of the audio over a window centred on each video frame (`envelope_s`; log,
  because loudness spans decades while the jaw opens in proportion to its logarithm far better
  than to its amplitude);
- the mouth smoothed by a Gaussian of one frame (the landmarks' own noise);
- both signals are high-passed (the mean over a moving window of `detrend_s` removed), so a slow
  drift in either (a head nodding, a level change) cannot correlate;
- the Pearson correlation at every whole-frame lag in +-max_lag (each over the frames both cover),
  the best lag refined to a fraction of a frame by a parabola through the peak and its neighbours.

Lag convention: a positive lag means the mouth moves *after* the audio (the video is late).

Confidence is the peak's height over the curve's typical level: (peak - median) / (MAD x 1.4826
+ 0.05), so a clip whose curve is a flat wiggle (a voice-over, another speaker) scores low even if
one of its wiggles is its maximum, while a clear peak over a noisy curve scores high. A peak on the
edge of the lag range is no peak at all (the true lag may lie beyond it).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d, uniform_filter1d

MAD_TO_STD = 1.4826
CONFIDENCE_FLOOR = 0.05  # keeps the confidence finite on a perfectly flat curve
NO_SYNC, OFFSET = "no_av_sync", "av_offset"
# The mesh's mouth opening carries frame-to-frame noise of its own (about a third of its second
# difference on the synthetic corpus); a Gaussian of one frame removes it and raises the in-sync
# correlation there from 0.56 to 0.58 while leaving a replaced voice's at 0.32.
MOUTH_SIGMA_FRAMES = 1.0


def envelope(samples: np.ndarray, rate: int, times: np.ndarray, window_s: float) -> np.ndarray:
    """log10 RMS (with a -80 dB floor relative to full scale) of `samples` over a window of
    `window_s` centred on each of `times` (seconds from the first sample)."""
    x = np.asarray(samples, dtype=np.float64)
    half = max(1, int(round(window_s * rate / 2)))
    power = np.concatenate([[0.0], np.cumsum(x * x)])
    centre = np.round(np.asarray(times, dtype=np.float64) * rate).astype(np.int64)
    a, b = np.clip(centre - half, 0, len(x)), np.clip(centre + half, 0, len(x))
    mean = np.where(b > a, (power[b] - power[a]) / np.maximum(b - a, 1), 0.0)
    return 0.5 * np.log10(mean + 1e-8)


def detrend(x: np.ndarray, frames: int) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if frames < 2 or len(x) < 2:
        return x - x.mean() if len(x) else x
    return x - uniform_filter1d(x, size=min(frames, len(x)), mode="nearest")


def lagged_correlation(audio: np.ndarray, mouth: np.ndarray, max_lag: int, min_overlap: int) -> tuple[np.ndarray, np.ndarray]:
    """Pearson correlation of audio[t] with mouth[t + lag] for lag in -max_lag..max_lag (NaN where
    fewer than min_overlap frames overlap or either side is constant)."""
    lags = np.arange(-max_lag, max_lag + 1)
    out = np.full(len(lags), np.nan)
    n = len(audio)
    for k, lag in enumerate(lags):
        a = audio[max(0, -lag):n - max(0, lag)]
        m = mouth[max(0, lag):n + min(0, lag)]
        if len(a) < min_overlap:
            continue
        a, m = a - a.mean(), m - m.mean()
        den = np.sqrt((a * a).sum() * (m * m).sum())
        if den > 0:
            out[k] = float((a * m).sum() / den)
    return lags, out


@dataclass(frozen=True)
class Sync:
    lag_frames: float  # refined to a fraction of a frame; NaN when nothing could be measured
    lag_s: float
    correlation: float  # the peak's Pearson correlation
    confidence: float
    flag: str | None  # None, NO_SYNC or OFFSET
    message: str

    def record(self) -> dict:
        d = asdict(self)
        for key in ("lag_frames", "lag_s", "correlation", "confidence"):
            d[key] = None if not np.isfinite(d[key]) else round(float(d[key]), 4)
        return d


def measure(samples: np.ndarray, rate: int, mouth: np.ndarray, fps: float, config,
            valid: np.ndarray | None = None) -> tuple[Sync, np.ndarray, np.ndarray]:
    """The clip's sync from its audio (starting with its first frame) and per-frame mouth opening.
    `valid` marks the frames whose mouth was measured (the others are filled from neighbours).
    `config` is any object with SyncConfig's fields (vtfset/config.py, section [sync]).
    Returns the figures, the lags (frames) and the correlation curve."""
    mouth = np.asarray(mouth, dtype=np.float64)
    n = len(mouth)
    if valid is not None and valid.any() and not valid.all():
        idx = np.arange(n)
        mouth = np.interp(idx, idx[valid], mouth[valid])
    if n > 2:
        mouth = gaussian_filter1d(mouth, MOUTH_SIGMA_FRAMES, mode="nearest")
    times = np.arange(n) / fps
    env = detrend(envelope(samples, rate, times, config.envelope_s), round(config.detrend_s * fps))
    mo = detrend(mouth, round(config.detrend_s * fps))
    max_lag = max(1, round(config.max_lag_s * fps))
    lags, curve = lagged_correlation(env, mo, max_lag, max(3, round(config.min_overlap_s * fps)))
    if not np.isfinite(curve).any():
        return (Sync(np.nan, np.nan, np.nan, np.nan, NO_SYNC,
                     f"{n} frames: too short for lags of +-{config.max_lag_s} s with {config.min_overlap_s} s "
                     "overlap, or a constant mouth or audio"), lags, curve)
    k = int(np.nanargmax(curve))
    peak = float(curve[k])
    finite = curve[np.isfinite(curve)]
    med = float(np.median(finite))
    spread = float(np.median(np.abs(finite - med))) * MAD_TO_STD
    confidence = (peak - med) / (spread + CONFIDENCE_FLOOR)
    fine = float(lags[k])
    if 0 < k < len(curve) - 1 and np.isfinite(curve[k - 1]) and np.isfinite(curve[k + 1]):
        y0, y1, y2 = curve[k - 1], curve[k], curve[k + 1]
        den = y0 - 2 * y1 + y2
        if den < 0:
            fine += float(np.clip(0.5 * (y0 - y2) / den, -0.5, 0.5))
    on_edge = k in (0, len(curve) - 1) or not (np.isfinite(curve[max(k - 1, 0)]) and np.isfinite(curve[min(k + 1, len(curve) - 1)]))
    lag_s = fine / fps
    if peak < config.min_correlation or confidence < config.min_confidence or on_edge:
        why = ("its peak is on the edge of the lag range" if on_edge else
               f"peak correlation {peak:.2f} (min {config.min_correlation}), confidence {confidence:.1f} "
               f"(min {config.min_confidence})")
        flag, message = NO_SYNC, f"the mouth does not follow the audio: {why}"
    elif abs(lag_s) > config.max_offset_s:
        flag, message = OFFSET, (f"audio and video are {lag_s * 1000:+.0f} ms apart (mouth after audio is +; "
                                 f"more than {config.max_offset_s * 1000:.0f} ms)")
    else:
        flag, message = None, f"in sync: mouth {lag_s * 1000:+.0f} ms after the audio"
    return Sync(fine, lag_s, peak, confidence, flag, message), lags, curve
