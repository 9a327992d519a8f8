"""Writing H.264 MP4s, with an optional mono AAC track: every video vtfset writes goes through here
(crops, QA overlays, animations, the synthetic corpus, test fixtures, injected defects, benches).

    with VideoWriter(path, 512, 512, 30, crf=18, preset="veryfast", audio_rate=16000) as video:
        for image in images:
            video.write(image)            # H x W x 3 uint8 RGB, or an av.VideoFrame
        video.audio(samples)              # muxed after the last frame
"""
from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np

from ..lazy import lazy_module
from .audio import mux_audio

av = lazy_module("av")


class VideoWriter:
    """One H.264 video stream (yuv420p) and optionally one mono AAC stream in a container.

    Frames get consecutive presentation times unless `write` is given one (in `time_base`). `threads`
    is x264's thread count; None leaves it to x264, whose output then depends on the machine's cores,
    so anything whose bytes are compared across machines passes 1."""

    def __init__(self, path: str | Path, width: int, height: int, fps: float, *, crf: int | str,
                 preset: str, threads: int | None = None, audio_rate: int | None = None,
                 time_base: Fraction | None = None, rotation: int = 0, format: str | None = None):
        self.path = Path(path)
        self.container = av.open(str(path), "w", format=format)
        self.stream = self.container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))  # 29.97 exactly
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, "yuv420p"
        if time_base is not None:
            self.stream.codec_context.time_base = time_base
        options = {"crf": str(crf), "preset": preset}
        if threads is not None:
            options["threads"] = str(threads)
        self.stream.options = options
        if rotation:
            self.stream.set_display_rotation(rotation)
        # The audio stream is added before any packet is written: a container's streams are fixed then.
        self.sound = self.container.add_stream("aac", rate=audio_rate, layout="mono") if audio_rate else None
        self._samples: np.ndarray | None = None
        self.frames = 0

    def match_colour(self, frame: av.VideoFrame) -> None:
        """Tag the stream with `frame`'s colour matrix and range: a crop that keeps its source's YUV
        values then reads back as the source's RGB."""
        self.stream.codec_context.colorspace = frame.colorspace
        self.stream.codec_context.color_range = frame.color_range

    def write(self, image: np.ndarray | av.VideoFrame, pts: int | None = None) -> None:
        frame = image if isinstance(image, av.VideoFrame) else av.VideoFrame.from_ndarray(
            np.ascontiguousarray(image), format="rgb24")
        if pts is None:
            frame.pts = self.frames
        else:
            frame.pts, frame.time_base = pts, self.stream.codec_context.time_base
        for packet in self.stream.encode(frame):
            self.container.mux(packet)
        self.frames += 1

    def audio(self, samples: np.ndarray) -> None:
        """Mono float32 samples at `audio_rate`, muxed when the video is finished."""
        if self.sound is None:
            raise ValueError(f"{self.path}: this writer has no audio stream (pass audio_rate)")
        self._samples = np.asarray(samples, np.float32)

    def close(self) -> None:
        try:
            for packet in self.stream.encode():
                self.container.mux(packet)
            if self._samples is not None:
                mux_audio(self.container, self.sound, self._samples)
        finally:
            self.container.close()

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, kind, error, trace) -> None:
        if kind is None:
            self.close()
        else:  # the file is abandoned: its caller writes to a partial name or removes it
            self.container.close()
