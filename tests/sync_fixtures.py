"""Synthetic talking videos whose audio is in sync, shifted, or another utterance's (test_sync.py,
test_mesh.py): the synthetic corpus's video stream copied packet by packet, its audio re-encoded."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np

from vtfset.media.audio import mux_audio
from vtfset.media.sync_training import shifted as audio_shifted
from vtfset.qa.defects import inject, read_audio, read_video, write_video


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
    return write_video(out, inject(read_video(video), "still"))
