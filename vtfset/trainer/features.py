"""Log-mel audio features aligned to the video frames by timestamps.

The audio is 16 kHz and the motion 30 fps: 16000 / 30 = 533.3 samples per frame is not an
integer, so a hop of 533 or 534 samples would drift from the frames (by a frame every ~18 s).
Instead the spectrogram is computed on a fine, uniform grid (hop 160 samples, 10 ms, centred
frames: STFT frame j is centred on sample j * hop) and each log-mel bin is linearly interpolated
at the exact frame times t_i = i / fps. The STFT window (n_fft = 512 samples, 32 ms) is about one
frame period long, so the interpolated vector describes the sound during that frame.

    mel = log_mel_frames(audio, n_frames, FeatureConfig())     # N x 80
    windows = group_windows(mel, 12)                            # ceil(N / 12) x 12 x 80
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch

from vtfset.media import mel as mel_scale
from vtfset.trainer.config import FeatureConfig


@functools.lru_cache(maxsize=8)  # the same few configs for every clip of a run
def mel_filterbank(config: FeatureConfig) -> torch.Tensor:
    """n_mels x (n_fft / 2 + 1) triangular filters (vtfset.media.mel's, as a tensor; shared, not
    to be written to)."""
    filters = mel_scale.mel_filterbank(config.n_mels, config.n_fft, config.sample_rate, config.f_min, config.f_max)
    return torch.from_numpy(filters.astype(np.float32))


def log_mel(audio: np.ndarray, config: FeatureConfig = FeatureConfig()) -> tuple[np.ndarray, np.ndarray]:
    """The log-mel spectrogram on the STFT grid: (T x n_mels float32, T frame-centre times in s)."""
    signal = torch.as_tensor(np.asarray(audio, dtype=np.float32).reshape(-1))
    if signal.numel() < config.n_fft // 2 + 1:  # reflect padding needs more samples than half a window
        signal = torch.nn.functional.pad(signal, (0, config.n_fft // 2 + 1 - signal.numel()))
    spectrum = torch.stft(signal, n_fft=config.n_fft, hop_length=config.hop_length, win_length=config.n_fft,
                          window=torch.hann_window(config.n_fft), center=True, pad_mode="reflect",
                          return_complex=True)
    power = spectrum.abs() ** 2  # bins x T
    mel = mel_filterbank(config) @ power
    values = torch.log(torch.clamp(mel, min=config.log_floor)).T.contiguous().numpy()
    times = np.arange(values.shape[0]) * config.hop_length / config.sample_rate
    return values, times


def log_mel_frames(audio: np.ndarray, n_frames: int, config: FeatureConfig = FeatureConfig()) -> np.ndarray:
    """N x n_mels: the log-mel spectrogram interpolated at the frame times i / fps, i < n_frames.

    Frames after the end of the audio (a clip's last partial window) read silence, the floor value.
    """
    values, times = log_mel(audio, config)
    frame_times = np.arange(n_frames) / config.fps
    # np.interp's arithmetic for every band at once (the grid and the frame times are the same
    # for all 80): the slope of the STFT frame interval each frame time falls in, times the offset.
    j = np.clip(np.searchsorted(times, frame_times, side="right") - 1, 0, len(times) - 2)
    v = values.astype(np.float64)
    slope = (v[j + 1] - v[j]) / (times[j + 1] - times[j])[:, None]
    out = slope * (frame_times - times[j])[:, None] + v[j]
    out[frame_times == times[-1]] = v[-1]
    out[frame_times > times[-1]] = math.log(config.log_floor)
    return out.astype(np.float32)


def group_windows(per_frame: np.ndarray, window: int, pad_value: float | None = None) -> np.ndarray:
    """ceil(N / w) x w x C: consecutive windows of w frames; the last one is padded with pad_value
    (or, when None, by repeating the last frame)."""
    n = len(per_frame)
    count = max(1, math.ceil(n / window))
    padded = count * window - n
    if padded:
        fill = (np.full((padded,) + per_frame.shape[1:], pad_value, per_frame.dtype) if pad_value is not None
                else np.repeat(per_frame[-1:], padded, axis=0))
        per_frame = np.concatenate([per_frame, fill])
    return per_frame.reshape((count, window) + per_frame.shape[1:])


def audio_envelope(audio: np.ndarray, n_frames: int, config: FeatureConfig = FeatureConfig()) -> np.ndarray:
    """N: the RMS level of the audio over each frame's span [t_i - 0.5/fps, t_i + 0.5/fps)."""
    audio = np.asarray(audio, dtype=np.float64).reshape(-1)
    centres = np.arange(n_frames) / config.fps
    half = 0.5 / config.fps
    # Python's round (half to even), as the spans were always cut; np.rint rounds the same way.
    a = np.clip(np.rint((centres - half) * config.sample_rate), 0, None).astype(np.int64)
    b = np.minimum(len(audio), np.rint((centres + half) * config.sample_rate)).astype(np.int64)
    # Each span's sum of squares by one reduceat over the span starts and ends (the even
    # entries; the odd ones are the gaps between spans), the same sums np.mean takes span by span.
    squares = np.concatenate([audio ** 2, [0.0]])  # an end at len(audio) is a valid index
    some = b > a
    sums = np.add.reduceat(squares, np.stack([a[some], b[some]], 1).reshape(-1))[::2]
    out = np.zeros(n_frames)
    out[some] = np.sqrt(sums / (b[some] - a[some]))
    return out
