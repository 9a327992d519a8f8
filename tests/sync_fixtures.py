"""Synthetic talking videos whose audio is in sync, shifted, or another utterance's (test_sync.py,
test_mesh.py): the synthetic corpus's video stream copied packet by packet, its audio re-encoded."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np

from vtfset.media.audio import mux_audio
from vtfset.media.sync_training import shifted as audio_shifted


def read_audio(path: Path) -> tuple[np.ndarray, int]:
    """A video's audio as mono float32 and its rate."""
    with av.open(str(path)) as c:
        stream = c.streams.audio[0]
        chunks = [f.to_ndarray().reshape(-1) for f in c.decode(stream)]
        return np.concatenate(chunks).astype(np.float32), stream.rate


def remux(video: Path, samples: np.ndarray, rate: int, out: Path) -> Path:
    """`video`'s video stream (copied, not re-encoded) with `samples` as its AAC audio."""
    with av.open(str(video)) as src, av.open(str(out), "w") as dst:
        vin = src.streams.video[0]
        vout = dst.add_stream_from_template(vin)
        aout = dst.add_stream("aac", rate=rate, layout="mono")
        for packet in src.demux(vin):
            if packet.dts is None:
                continue
            packet.stream = vout
            dst.mux(packet)
        mux_audio(dst, aout, samples.astype(np.float32))
    return out


def shifted(video: Path, seconds: float, out: Path) -> Path:
    """The audio `seconds` later than the video (earlier when negative), silence filling the gap."""
    samples, rate = read_audio(video)
    return remux(video, audio_shifted(samples, rate, seconds), rate, out)


def replaced(video: Path, other: Path, out: Path) -> Path:
    """`video` with `other`'s audio, cut or padded with silence to the same length."""
    samples, rate = read_audio(video)
    voice, other_rate = read_audio(other)
    assert other_rate == rate, (other, other_rate, rate)
    voice = np.concatenate([voice, np.zeros(max(0, len(samples) - len(voice)), np.float32)])[:len(samples)]
    return remux(video, voice, rate, out)


def still(video: Path, out: Path) -> Path:
    """`video`'s first frame held for as many frames as it has, over its own audio: a photograph
    over speech (the mouth never moves)."""
    samples, rate = read_audio(video)
    with av.open(str(video)) as src:
        vin = src.streams.video[0]
        frames = [f for f in src.decode(vin)]
        first, rate_v = frames[0].to_ndarray(format="rgb24"), vin.average_rate
    with av.open(str(out), "w") as dst:
        vout = dst.add_stream("libx264", rate=rate_v)
        vout.width, vout.height, vout.pix_fmt = first.shape[1], first.shape[0], "yuv420p"
        aout = dst.add_stream("aac", rate=rate, layout="mono")
        for _ in frames:
            for packet in vout.encode(av.VideoFrame.from_ndarray(first, format="rgb24")):
                dst.mux(packet)
        for packet in vout.encode():
            dst.mux(packet)
        mux_audio(dst, aout, samples.astype(np.float32))
    return out
