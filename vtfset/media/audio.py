"""Clip audio: the first audio stream, down-mixed to mono and resampled (soxr, high quality) to the
recipe's rate, cut by time on the same grid as the video frames.

Sample g of the output lies at time origin + g / rate, where origin is the video's first frame. A
clip of grid frames [a, b) at fps F therefore has samples round(a*rate/F) .. round(b*rate/F) - 1,
exactly, so audio and frames of consecutive clips tile the timeline with no sample lost or repeated.
"""

from __future__ import annotations

import wave
from pathlib import Path

import numpy as np
import soxr

from vtfset.lazy import lazy_module

av = lazy_module("av")

# Decoded before the span and after it, so the resampler's filter has real signal at both edges.
_MARGIN_S = 0.25


class AudioError(Exception):
    pass


def sample_range(first_frame: int, stop_frame: int, fps: float, rate: int) -> tuple[int, int]:
    return round(first_frame * rate / fps), round(stop_frame * rate / fps)


def read_span(path: str | Path, origin: float, g0: int, g1: int, rate: int) -> tuple[np.ndarray, int]:
    """Mono float32 samples g0..g1-1 of the grid at `rate`; returns them and how many were padded
    with silence because the stream ended early or started late."""
    t0, t1 = origin + g0 / rate, origin + g1 / rate
    with av.open(str(path)) as container:
        if not container.streams.audio:
            raise AudioError(f"{path}: no audio stream")
        stream = container.streams.audio[0]
        if t0 - _MARGIN_S > 0:
            container.seek(int((t0 - _MARGIN_S) / stream.time_base), stream=stream, backward=True)
        chunks, chunk_t0, src_rate = [], None, None
        try:
            for frame in container.decode(stream):
                ft = float(frame.pts * frame.time_base) if frame.pts is not None else None
                if ft is None:
                    ft = chunk_t0 + sum(len(c) for c in chunks) / src_rate if chunk_t0 is not None else 0.0
                src_rate = frame.sample_rate
                if ft + frame.samples / src_rate < t0 - _MARGIN_S:
                    continue
                x = frame.to_ndarray()
                # Planar formats are channels x samples; packed ones 1 x (samples * channels).
                if not frame.format.is_planar:
                    x = x.reshape(-1, len(frame.layout.channels)).T
                mono = x.astype(np.float32).mean(axis=0)
                if np.issubdtype(x.dtype, np.integer):
                    mono /= float(np.iinfo(x.dtype).max)
                if chunk_t0 is None:
                    chunk_t0 = ft
                chunks.append(mono)
                if ft > t1 + _MARGIN_S:
                    break
        except av.error.FFmpegError as e:
            raise AudioError(f"{path}: audio decoding failed ({e})") from None
    n = g1 - g0
    out = np.zeros(n, np.float32)
    if not chunks:
        return out, n
    signal = np.concatenate(chunks)
    resampled = soxr.resample(signal, src_rate, rate, quality="HQ").astype(np.float32)
    offset = round((chunk_t0 - t0) * rate)  # where the decoded audio starts, in output samples
    src_lo, dst_lo = max(0, -offset), max(0, offset)
    count = max(0, min(len(resampled) - src_lo, n - dst_lo))
    out[dst_lo:dst_lo + count] = resampled[src_lo:src_lo + count]
    return out, n - count


def write_wav(path: str | Path, samples: np.ndarray, rate: int) -> None:
    """16-bit PCM mono WAV; the standard library's writer is all a mono PCM file needs."""
    pcm = np.clip(np.round(samples * 32767.0), -32768, 32767).astype("<i2")
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(pcm.tobytes())


def read_wav(path: str | Path) -> tuple[np.ndarray, int]:
    with wave.open(str(path), "rb") as w:
        data = np.frombuffer(w.readframes(w.getnframes()), dtype="<i2")
        return data.astype(np.float32) / 32767.0, w.getframerate()


def mux_audio(out: av.container.OutputContainer, stream: av.audio.stream.AudioStream, samples: np.ndarray) -> None:
    """Encode mono float32 samples into an audio stream of `out` (every generated video's audio: the
    synthetic corpus, animations, test fixtures), in AAC-sized frames."""
    block = 1024  # AAC's frame size
    for start in range(0, len(samples), block):
        frame = av.AudioFrame.from_ndarray(np.ascontiguousarray(samples[None, start:start + block], dtype=np.float32),
                                           format="flt", layout="mono")
        frame.sample_rate, frame.pts = stream.rate, start
        for packet in stream.encode(frame):
            out.mux(packet)
    for packet in stream.encode():
        out.mux(packet)
