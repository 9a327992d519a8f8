"""Log-mel spectra in numpy: the audio side of the sync measure, and the trainer's filterbank.

The trainer computes its spectrogram with torch.stft; the media stages do not load torch (it
would add seconds to every worker's start), so the short-time transform here is numpy's. Both use
the same triangular filterbank.
"""

from __future__ import annotations

import numpy as np


def hz_to_mel(hz: np.ndarray) -> np.ndarray:
    """HTK's mel scale."""
    return 2595.0 * np.log10(1.0 + np.asarray(hz, dtype=np.float64) / 700.0)


def mel_to_hz(mel: np.ndarray) -> np.ndarray:
    return 700.0 * (10.0 ** (np.asarray(mel, dtype=np.float64) / 2595.0) - 1.0)


def mel_filterbank(n_mels: int, n_fft: int, rate: int, f_min: float, f_max: float) -> np.ndarray:
    """n_mels x (n_fft / 2 + 1) triangular filters, equally spaced on the HTK mel scale, each
    normalised to unit area (Slaney's normalisation) so the bands' energies are comparable."""
    frequencies = np.linspace(0.0, rate / 2, n_fft // 2 + 1)
    edges = mel_to_hz(np.linspace(hz_to_mel(f_min), hz_to_mel(f_max), n_mels + 2))
    lower, centre, upper = edges[:-2, None], edges[1:-1, None], edges[2:, None]
    rising = (frequencies[None] - lower) / (centre - lower)
    falling = (upper - frequencies[None]) / (upper - centre)
    return np.maximum(0.0, np.minimum(rising, falling)) * (2.0 / (upper - lower))


def power_spectrogram(samples: np.ndarray, n_fft: int, hop: int) -> np.ndarray:
    """T x (n_fft / 2 + 1) power of a periodic-Hann STFT whose frame j is centred on sample j * hop
    (zero padded at both ends)."""
    x = np.asarray(samples, dtype=np.float64).reshape(-1)
    count = len(x) // hop + 1
    padded = np.pad(x, (n_fft // 2, n_fft))
    frames = padded[np.arange(count)[:, None] * hop + np.arange(n_fft)[None]]
    from scipy.signal import get_window  # scipy.signal takes most of a second to import

    return np.abs(np.fft.rfft(frames * get_window("hann", n_fft)[None], axis=1)) ** 2
