"""Streaming video decode onto a constant frame-rate grid, by presentation time.

Output frame k is the source frame on screen at instant t0 + k / fps: each source frame covers the
time from its own timestamp to the next one's. So variable frame rate sources, and rates such as
22.13, 25, 29.97 or 60 fps, land on the right instants; frames are repeated or dropped by time, never
by index. Only the current and the previous frame are held, whatever the video's length.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from vtfset.lazy import lazy_module

av = lazy_module("av")

# Timestamps are rounded to the stream's time base; an output instant within this of a frame's
# timestamp counts as on that frame, so 30 fps sources are not shifted by one frame by rounding.
_EPS_S = 1e-4


@dataclass(frozen=True)
class GridFrame:
    index: int  # k on the output grid (0 = the first frame of the span)
    time: float  # t0 + k / fps, seconds on the source's timeline
    frame: av.VideoFrame  # the source frame shown at that instant (the same object when repeated)
    source_time: float  # that frame's own presentation time


class DecodeError(Exception):
    pass


def _frame_time(frame: av.VideoFrame) -> float | None:
    if frame.pts is None:
        return None
    return float(frame.pts * frame.time_base)


def video_origin(path: str | Path) -> float:
    """The presentation time of a video's first frame: time zero of its frame grid."""
    with av.open(str(path)) as c:
        for frame in c.decode(c.streams.video[0]):
            t = _frame_time(frame)
            return 0.0 if t is None else t
    raise DecodeError(f"{path}: no decodable video frame")


def codec_threads(stream, threads: int) -> None:
    """Let FFmpeg decode (or encode) `stream` with `threads` threads; 0 leaves it FFmpeg's choice.

    A worker pool already keeps every core busy with one item per core, and then one thread per
    codec is the cheapest: measured on this project's 2-core machine, FFmpeg's threads cost 2.0 ms of
    CPU per 720p H.264 frame against 1.55 ms single-threaded, and x264's 5.8 ms per 512 crop against
    3.6 ms (docs/benchmarks.md). Executors hand each item its share of the cores (`Budget.threads`).
    """
    stream.thread_type = "AUTO"
    if threads > 0:
        stream.codec_context.thread_count = threads


def frames_at_rate(path: str | Path, fps: float, origin: float, first: int = 0, stop: int | None = None,
                   threads: int = 0) -> Iterator[GridFrame]:
    """Yield grid frames first..stop-1 of the grid t = origin + k / fps (stop=None: to the end).

    The last source frame is taken to last one nominal frame duration, so a video's grid ends where
    its last frame would be replaced.
    """
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        codec_threads(stream, threads)
        start_t = origin + first / fps
        if first > 0:
            # Seek lands on a keyframe at or before the target; frames before it are decoded and skipped.
            container.seek(int(max(start_t - 1.0, 0) / stream.time_base), stream=stream, backward=True)
        nominal = 1.0 / float(stream.average_rate or stream.guessed_rate or fps)
        k = first
        prev: av.VideoFrame | None = None
        prev_t = -math.inf
        try:
            for frame in container.decode(stream):
                t = _frame_time(frame)
                if t is None:
                    t = prev_t + nominal if prev is not None else origin
                if t <= prev_t:
                    continue  # a duplicate or out-of-order timestamp adds no new instant
                while prev is not None and origin + k / fps < t - _EPS_S:
                    if stop is not None and k >= stop:
                        return
                    if origin + k / fps >= prev_t - _EPS_S:
                        yield GridFrame(k, origin + k / fps, prev, prev_t)
                    k += 1
                prev, prev_t = frame, t
        except av.error.FFmpegError as e:
            raise DecodeError(f"{path}: decoding stopped near {prev_t:.3f} s ({e})") from None
        if prev is None:
            return
        while stop is None or k < stop:
            tk = origin + k / fps
            if tk >= prev_t + nominal - _EPS_S:
                break
            if tk >= prev_t - _EPS_S:
                yield GridFrame(k, tk, prev, prev_t)
            k += 1


def to_rgb(frame: av.VideoFrame, max_side: int | None = None) -> tuple[np.ndarray, float]:
    """The frame as upright RGB (display rotation applied), at most max_side pixels on its long side.

    Returns the image and its scale relative to the full-size upright frame. Scaling happens in
    swscale while converting from YUV, which is far cheaper than converting then resizing.
    """
    w, h = frame.width, frame.height
    scale = 1.0
    if max_side is not None and max(w, h) > max_side:
        scale = max_side / max(w, h)
        w, h = max(2, round(w * scale)), max(2, round(h * scale))
        img = frame.reformat(width=w, height=h, format="rgb24").to_ndarray()
    else:
        img = frame.to_ndarray(format="rgb24")
    # FFmpeg's display matrix angle is counter-clockwise; np.rot90 with k=1 rotates counter-clockwise.
    turns = round(frame.rotation / 90) % 4
    if turns:
        img = np.ascontiguousarray(np.rot90(img, k=turns))
    return img, scale


def upright_size(frame: av.VideoFrame) -> tuple[int, int]:
    """(width, height) of the frame as displayed."""
    if round(frame.rotation / 90) % 2:
        return frame.height, frame.width
    return frame.width, frame.height
