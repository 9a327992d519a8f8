"""Streaming a crop video into the encoder's input: frames scaled to DECA's 224 x 224 while they are
decoded, batched, and prefetched in a background thread."""

from __future__ import annotations

import queue
import threading
from pathlib import Path
from typing import Iterator

import numpy as np

from ..lazy import lazy_module
from ..media.decode import codec_threads
from .contract import INPUT_SIZE

av = lazy_module("av")


def frames_224(video: Path, threads: int = 0) -> Iterator[np.ndarray]:
    """The crop video's frames as DECA's input, 3 x 224 x 224 uint8 RGB, one at a time, decoded
    with `threads` threads (0: FFmpeg's choice)."""
    with av.open(str(video)) as container:
        stream = container.streams.video[0]
        codec_threads(stream, threads)
        for frame in container.decode(stream):
            # Scaled by swscale's area filter while converting from YUV: twice as fast as converting
            # the 512 frame to RGB and resizing it after.
            small = frame.reformat(width=INPUT_SIZE, height=INPUT_SIZE, format="rgb24", interpolation="AREA")
            yield small.to_ndarray().transpose(2, 0, 1)


def batches(video: Path, batch: int, threads: int = 0) -> Iterator[np.ndarray]:
    """N x 3 x 224 x 224 float32 batches in [0, 1]."""
    images = []
    for image in frames_224(video, threads):
        images.append(image)
        if len(images) == batch:
            yield np.stack(images).astype(np.float32) / 255.0
            images = []
    if images:
        yield np.stack(images).astype(np.float32) / 255.0


def prefetch(iterator: Iterator[np.ndarray], depth: int = 2) -> Iterator[np.ndarray]:
    """Produce the next batches in a background thread while the caller runs the encoder:
    onnxruntime and FFmpeg both release the GIL, so decoding overlaps inference."""
    items: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def put(value: object) -> None:
        while not stop.is_set():
            try:
                items.put(value, timeout=0.1)
                return
            except queue.Full:
                continue

    def produce() -> None:
        try:
            for value in iterator:
                if stop.is_set():
                    return
                put(value)
            put(done)
        except BaseException as e:  # noqa: BLE001 - handed to the consumer, which re-raises it
            put(e)

    worker = threading.Thread(target=produce, daemon=True)
    worker.start()
    try:
        while True:
            value = items.get()
            if value is done:
                return
            if isinstance(value, BaseException):
                raise value
            yield value
    finally:
        stop.set()  # the consumer stopped early (an error): let the producer finish and close the video
        worker.join()
