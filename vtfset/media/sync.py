"""Audio-visual sync: does the mouth in a clip move with its audio, and how late?

Method: FaceSync's linear operator (Slaney & Covell, "FaceSync: A linear operator for measuring
synchronization of video facial images and audio tracks", NIPS 2000) on the dense mesh's lips.
A canonical correlation analysis (CCA), learned once on clips known to be in sync, finds the
directions in which the sound and the lips' shape vary together; a clip's sync is how well its own
audio and lips agree along those directions at each lag.

- lips: nine shape figures per frame from Face Mesh (vtfset/face/mesh.py `lip_shape`: inner and
  outer lip heights and widths, jaw drop, upper lip, chin, the corners' height, the inner area),
  in the face's own frame and scale, smoothed by a Gaussian of one frame (the mesh's own noise);
- audio: log-mel bands, log energy and spectral flux per frame (vtfset/media/mel.py), with the
  frames `context` before and after each frame stacked beside it (the mouth moves before and after
  the sound it makes);
- both high-passed per clip (the mean over a moving window of `detrend_s` removed) and scaled to
  unit variance, so a person's lip size, a level change or a head drifting never correlates;
- the model: the first `components` canonical directions of each side, ridge-regularised, and
  their canonical correlations as weights;
- a clip's curve: at every whole-frame lag in +-max_lag, the weighted mean over components of the
  Pearson correlation between the audio's projection and the lips' projection shifted by the lag
  (over the frames both cover); the best lag refined by a parabola through the peak.

Why not the audio envelope against the mouth opening (this module's first method): on real speech
one opening and one loudness are too weak a pair; on the calibration set of real clips the
envelope found the in-sync lag on fewer than a third (docs/media.md). Why not SyncNet itself: its
weights are not ours to ship, and it wants a GPU; a learned linear map on the mesh the pipeline
already measures costs nothing and carries its training command (`vtfset qa sync-model`).

Lag convention: a positive lag means the mouth moves *after* the audio (the video is late).

Confidence, SyncNet-style: how far the peak stands out of the curve over the lags searched,
(peak - median) / (MAD x 1.4826 + 0.05); a flat wiggle (a voice-over, another speaker) scores low
even when one of its wiggles is its maximum. A peak on the edge of the lag range is no peak at all.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..face.mesh import LIP_SHAPE, lip_shape
from .mel import mel_filterbank, power_spectrogram

MAD_TO_STD = 1.4826
CONFIDENCE_FLOOR = 0.05  # keeps the confidence finite on a perfectly flat curve
NO_SYNC, OFFSET = "no_av_sync", "av_offset"
LOG_FLOOR = 1e-8
ASSETS = Path(__file__).resolve().parent.parent / "assets"
# The bundled models and their checksums (a damaged or swapped file is refused, not silently used):
# "real", trained on the real calibration clips, for video of people; "synthetic", trained on the
# synthetic corpus, whose stand-in head's lips move by a law of their own (the demo recipe's).
BUNDLED = {
    "real": (ASSETS / "sync_cca_real_v1.npz", "48fa1bd7e6788d8cac8cb7a5bb5e972423bad0c4832128b432df5b9d6c5162be"),
    "synthetic": (ASSETS / "sync_cca_synthetic_v1.npz", "40e621f0a0632e851dcd0141d53f07d44664d9cb4b32b28836be7faaf300b693"),
}


def model_path(name: str) -> Path:
    """sync.model: a bundled model's name, or a file (`vtfset qa sync-model --out`)."""
    return BUNDLED[name][0] if name in BUNDLED else Path(name)


class SyncModelError(Exception):
    pass


@dataclass(frozen=True)
class Features:
    """How a model's features are made; training fixes them, and measuring must use the same."""

    n_mels: int = 24
    n_fft: int = 512  # 32 ms: about one 30 fps frame
    hop: int = 160  # 10 ms grid, averaged over each frame's span
    f_min: float = 80.0
    f_max: float = 7600.0
    context: int = 3  # audio frames before and after each frame, stacked beside it (+-100 ms)
    detrend_s: float = 1.0
    lip_sigma_frames: float = 1.0


@dataclass(frozen=True)
class SyncModel:
    audio: np.ndarray  # audio features x components
    lips: np.ndarray  # lip features x components
    weights: np.ndarray  # the components' canonical correlations on the training clips
    features: Features = Features()
    info: dict = field(default_factory=dict)  # trained on what, by which command

    def save(self, path: str | Path) -> None:
        with open(path, "wb") as f:
            np.savez(f, audio=self.audio, lips=self.lips, weights=self.weights,
                     features=json.dumps(asdict(self.features)), info=json.dumps(self.info, sort_keys=True))

    @classmethod
    def load(cls, name: str) -> "SyncModel":
        """A bundled model by name (checksum checked) or a trained one's file."""
        path = model_path(name)
        if not path.is_file():
            raise SyncModelError(f"{path}: no sync model file (sync.model is {', '.join(map(repr, BUNDLED))} or a "
                                 "file from `vtfset qa sync-model --out`)")
        if name in BUNDLED and sha256(path) != BUNDLED[name][1]:
            raise SyncModelError(f"{path}: the bundled sync model's checksum is not {BUNDLED[name][1]} (damaged?)")
        try:
            with np.load(path, allow_pickle=False) as z:
                model = cls(z["audio"].astype(np.float64), z["lips"].astype(np.float64),
                            z["weights"].astype(np.float64), Features(**json.loads(str(z["features"]))),
                            json.loads(str(z["info"])))
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise SyncModelError(f"{path}: not a sync model ({e})") from None
        features = model.features
        width = (features.n_mels + 2) * (2 * features.context + 1)
        if model.audio.shape[0] != width or model.lips.shape[0] != len(LIP_SHAPE) or \
                not (model.audio.shape[1] == model.lips.shape[1] == len(model.weights)):
            raise SyncModelError(f"{path}: projections {model.audio.shape} and {model.lips.shape}, expected "
                                 f"{width} and {len(LIP_SHAPE)} rows and {len(model.weights)} components")
        return model


def sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def standardise(x: np.ndarray, frames: int) -> np.ndarray:
    """Each column high-passed (its moving mean over `frames` removed) and scaled to unit variance."""
    from scipy.ndimage import uniform_filter1d

    x = np.asarray(x, dtype=np.float64)
    if frames >= 2 and len(x) >= 2:
        x = x - uniform_filter1d(x, size=min(frames, len(x)), axis=0, mode="nearest")
    x = x - x.mean(0)
    return x / np.maximum(x.std(0), 1e-8)


def with_context(x: np.ndarray, context: int) -> np.ndarray:
    """N x C -> N x C(2 context + 1): each frame beside its neighbours (edges repeated)."""
    n = len(x)
    index = np.clip(np.arange(n)[:, None] + np.arange(-context, context + 1)[None], 0, max(n - 1, 0))
    return x[index].reshape(n, -1)


def audio_features(samples: np.ndarray, rate: int, frames: int, fps: float, features: Features) -> np.ndarray:
    """N x (n_mels + 2): log-mel bands, log energy and spectral flux over each frame's span."""
    from scipy.ndimage import uniform_filter1d

    power = power_spectrogram(samples, features.n_fft, features.hop)
    mel = np.log(power @ mel_filterbank(features.n_mels, features.n_fft, rate, features.f_min, features.f_max).T
                 + LOG_FLOOR)
    energy = np.log(power.sum(1) + LOG_FLOOR)
    flux = np.concatenate([[0.0], np.maximum(np.diff(mel, axis=0), 0).sum(1)])
    grid = np.column_stack([mel, energy, flux])
    grid = uniform_filter1d(grid, max(1, round(rate / fps / features.hop)), axis=0, mode="nearest")
    times, at = np.arange(len(grid)) * features.hop / rate, np.arange(frames) / fps
    return np.column_stack([np.interp(at, times, grid[:, j]) for j in range(grid.shape[1])])


def lip_features(points: np.ndarray, features: Features, valid: np.ndarray | None = None) -> np.ndarray:
    """N x len(LIP_SHAPE); frames whose mesh was not measured are filled from their neighbours."""
    from scipy.ndimage import gaussian_filter1d

    lips = lip_shape(points)
    n = len(lips)
    if valid is not None and valid.any() and not valid.all():
        index = np.arange(n)
        lips = np.column_stack([np.interp(index, index[valid], lips[valid, j]) for j in range(lips.shape[1])])
    return gaussian_filter1d(lips, features.lip_sigma_frames, axis=0, mode="nearest") if n > 2 else lips


def clip_features(samples: np.ndarray, rate: int, points: np.ndarray, fps: float, features: Features,
                  valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The clip's audio and lip features, standardised, ready for a model (or for training one)."""
    frames, detrend = len(points), round(features.detrend_s * fps)
    audio = with_context(standardise(audio_features(samples, rate, frames, fps, features), detrend), features.context)
    return audio, standardise(lip_features(points, features, valid), detrend)


def train(clips: list[tuple[np.ndarray, np.ndarray]], features: Features, components: int = 3,
          ridge: float = 0.1, info: dict | None = None) -> SyncModel:
    """CCA of audio against lips over in-sync clips' (audio, lips) features, ridge-regularised
    (each side's covariance plus `ridge` x identity, its features being unit-variance)."""
    audio = np.concatenate([a for a, _ in clips])
    lips = np.concatenate([v for _, v in clips])
    audio, lips = audio - audio.mean(0), lips - lips.mean(0)
    n = len(audio)
    if n < 10 * lips.shape[1]:
        raise SyncModelError(f"{n} frames are too few to train a sync model on (at least {10 * lips.shape[1]})")
    caa = audio.T @ audio / n + ridge * np.eye(audio.shape[1])
    cvv = lips.T @ lips / n + ridge * np.eye(lips.shape[1])

    def inverse_root(c: np.ndarray) -> np.ndarray:
        w, u = np.linalg.eigh(c)
        return (u / np.sqrt(w)) @ u.T

    wa, wv = inverse_root(caa), inverse_root(cvv)
    u, s, vt = np.linalg.svd(wa @ (audio.T @ lips / n) @ wv)
    # A canonical pair's sign is arbitrary: fix it so the lips' first weight is positive (the same
    # clips train the same file).
    signs = np.sign((wv @ vt.T[:, :components])[0])
    signs[signs == 0] = 1
    return SyncModel((wa @ u[:, :components]) * signs, (wv @ vt.T[:, :components]) * signs, s[:components],
                     features, dict(info or {}, frames=n))


def sync_curve(model: SyncModel, audio: np.ndarray, lips: np.ndarray, max_lag: int,
               min_overlap: int) -> tuple[np.ndarray, np.ndarray]:
    """Lags -max_lag..max_lag and the weighted mean canonical correlation at each (NaN where fewer
    than min_overlap frames overlap)."""
    a_all, v_all = audio @ model.audio, lips @ model.lips
    n = len(a_all)
    lags = np.arange(-max_lag, max_lag + 1)
    out = np.full(len(lags), np.nan)
    for k, lag in enumerate(lags):
        a = a_all[max(0, -lag):n - max(0, lag)]
        v = v_all[max(0, lag):n + min(0, lag)]
        if len(a) < min_overlap:
            continue
        a, v = a - a.mean(0), v - v.mean(0)
        den = np.sqrt((a * a).sum(0) * (v * v).sum(0))
        r = np.where(den > 0, (a * v).sum(0) / np.maximum(den, 1e-300), 0.0)
        out[k] = float((r * model.weights).sum() / model.weights.sum())
    return lags, out


@dataclass(frozen=True)
class Sync:
    lag_frames: float  # refined to a fraction of a frame; NaN when nothing could be measured
    lag_s: float
    correlation: float  # the curve's peak
    confidence: float
    flag: str | None  # None, NO_SYNC or OFFSET
    message: str

    def record(self) -> dict:
        d = asdict(self)
        for key in ("lag_frames", "lag_s", "correlation", "confidence"):
            d[key] = None if not np.isfinite(d[key]) else round(float(d[key]), 4)
        return d


def judge(lags: np.ndarray, curve: np.ndarray, fps: float, config) -> Sync:
    """The best lag, its peak and confidence, and the flag the config's thresholds give them."""
    if not np.isfinite(curve).any():
        return Sync(np.nan, np.nan, np.nan, np.nan, NO_SYNC,
                    f"too short for lags of +-{config.max_lag_s} s with {config.min_overlap_s} s overlap")
    k = int(np.nanargmax(curve))
    peak = float(curve[k])
    finite = curve[np.isfinite(curve)]
    med = float(np.median(finite))
    spread = float(np.median(np.abs(finite - med))) * MAD_TO_STD
    confidence = (peak - med) / (spread + CONFIDENCE_FLOOR)
    fine = float(lags[k])
    inside = 0 < k < len(curve) - 1 and np.isfinite(curve[k - 1]) and np.isfinite(curve[k + 1])
    if inside:
        y0, y1, y2 = curve[k - 1], curve[k], curve[k + 1]
        den = y0 - 2 * y1 + y2
        if den < 0:
            fine += float(np.clip(0.5 * (y0 - y2) / den, -0.5, 0.5))
    lag_s = fine / fps
    if peak < config.min_correlation or confidence < config.min_confidence or not inside:
        why = ("its peak is on the edge of the lag range" if not inside else
               f"peak correlation {peak:.2f} (min {config.min_correlation}), confidence {confidence:.1f} "
               f"(min {config.min_confidence})")
        flag, message = NO_SYNC, f"the mouth does not follow the audio: {why}"
    elif abs(lag_s) > config.max_offset_s:
        flag, message = OFFSET, (f"audio and video are {lag_s * 1000:+.0f} ms apart (mouth after audio is +; "
                                 f"more than {config.max_offset_s * 1000:.0f} ms)")
    else:
        flag, message = None, f"in sync: mouth {lag_s * 1000:+.0f} ms after the audio"
    return Sync(fine, lag_s, peak, confidence, flag, message)


def measure(samples: np.ndarray, rate: int, points: np.ndarray, fps: float, config, model: SyncModel,
            valid: np.ndarray | None = None) -> tuple[Sync, np.ndarray, np.ndarray]:
    """The clip's sync from its audio (starting with its first frame) and its Face Mesh points
    (N x 468 x 3); `valid` marks the frames whose mesh was measured. `config` is any object with
    SyncConfig's fields (vtfset/config.py, section [sync]). Returns the figures, the lags (frames)
    and the curve."""
    audio, lips = clip_features(samples, rate, points, fps, model.features, valid)
    lags, curve = sync_curve(model, audio, lips, max(1, round(config.max_lag_s * fps)),
                             max(3, round(config.min_overlap_s * fps)))
    return judge(lags, curve, fps, config), lags, curve


def envelope(samples: np.ndarray, rate: int, times: np.ndarray, window_s: float) -> np.ndarray:
    """log10 RMS (with a -80 dB floor relative to full scale) of `samples` over a window of
    `window_s` centred on each of `times` (seconds from the first sample): mesh.npz keeps it beside
    the mouth for plots."""
    x = np.asarray(samples, dtype=np.float64)
    half = max(1, int(round(window_s * rate / 2)))
    power = np.concatenate([[0.0], np.cumsum(x * x)])
    centre = np.round(np.asarray(times, dtype=np.float64) * rate).astype(np.int64)
    a, b = np.clip(centre - half, 0, len(x)), np.clip(centre + half, 0, len(x))
    mean = np.where(b > a, (power[b] - power[a]) / np.maximum(b - a, 1), 0.0)
    return 0.5 * np.log10(mean + 1e-8)
