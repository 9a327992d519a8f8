"""`vtfset animate`: any audio file PyAV reads (wav, flac, mp3, m4a, ...; any rate, mono or
stereo) -> 16 kHz mono -> the run's predicted coefficients (saved as .npz beside the video) -> a
video of the stand-in head saying it, H.264 + AAC, with the audio muxed in.

    animate("runs/tiny", "speech.mp3", "out.mp4")    # writes out.mp4 and out.npz

The head is the bundled stand-in (identity at its mean shape and albedo, ambient light, a fixed
frontal camera), with the predicted detail code turned into wrinkles by the stand-in detail
decoder, as `vtfset synth` renders it.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import av
import numpy as np

from vtfset.heads.layout import JAW_ROTATION
from vtfset.media.encode import VideoWriter
from vtfset.trainer import checkpoint
from vtfset.trainer.data import motion_to_arrays
from vtfset.trainer.errors import TrainerError
from vtfset.trainer.eval import predict_clip



@dataclass(frozen=True)
class AnimateConfig:
    size: int = 256  # square video, pixels
    camera: tuple[float, float, float] = (7.0, 0.0, 0.015)  # DECA (s, tx, ty): the head filling the frame
    crf: int = 20
    preset: str = "veryfast"
    background: tuple[int, int, int] = (40, 40, 48)


def read_audio(path: str | os.PathLike[str], rate: int) -> np.ndarray:
    """The first audio stream of a file, down-mixed to mono and resampled to `rate` (FFmpeg's
    resampler through PyAV), as float32 in [-1, 1]."""
    path = Path(path)
    if not path.is_file():
        raise TrainerError(f"{path}: no such audio file")
    chunks = []
    try:
        with av.open(str(path)) as container:
            if not container.streams.audio:
                raise TrainerError(f"{path}: no audio stream")
            resampler = av.AudioResampler(format="flt", layout="mono", rate=rate)
            for frame in container.decode(container.streams.audio[0]):
                frame.pts = None  # let the resampler count samples, not trust the file's timestamps
                for out in resampler.resample(frame):
                    chunks.append(out.to_ndarray().reshape(-1))
            for out in resampler.resample(None):
                chunks.append(out.to_ndarray().reshape(-1))
    except av.error.FFmpegError as e:
        raise TrainerError(f"{path}: cannot decode audio ({e})") from None
    if not chunks:
        raise TrainerError(f"{path}: the audio stream has no samples")
    return np.clip(np.concatenate(chunks).astype(np.float32), -1.0, 1.0)


PROGRESS_EVERY_S = 5.0  # a long utterance takes minutes to render: say how far it is


def animate(run: str | os.PathLike[str], audio_path: str | os.PathLike[str], out: str | os.PathLike[str],
            config: AnimateConfig = AnimateConfig(), log: Callable[[str], None] = lambda line: None) -> tuple[Path, Path]:
    """Write the video and the coefficients (.npz, same stem); returns both paths. `log` hears
    each step, and the rendering's frames every PROGRESS_EVERY_S."""
    model = checkpoint.load_model(Path(run))
    features = model.config.features
    audio = read_audio(audio_path, features.sample_rate)
    n_frames = max(1, int(round(len(audio) / features.sample_rate * features.fps)))
    log(f"predicting {n_frames} frames ({n_frames / features.fps:.1f} s of audio)")
    started = time.perf_counter()
    motion = predict_clip(model, audio, n_frames)
    log(f"predicted in {time.perf_counter() - started:.1f} s; rendering")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    arrays = motion_to_arrays(motion)
    npz_path = out.with_suffix(".npz")
    partial = npz_path.with_name(npz_path.stem + ".partial.npz")
    np.savez(partial, **arrays, time=np.arange(n_frames) / features.fps,
             fps=np.float64(features.fps), sample_rate=np.int64(features.sample_rate))
    os.replace(partial, npz_path)
    render_video(arrays, audio, features.fps, features.sample_rate, out, config, log)
    return out, npz_path


def render_video(arrays: dict[str, np.ndarray], audio: np.ndarray, fps: float, rate: int, out: Path,
                 config: AnimateConfig = AnimateConfig(), log: Callable[[str], None] = lambda line: None) -> Path:
    """Render the stand-in head for per-frame pose / exp / detail and mux the audio (H.264 + AAC)."""
    from vtfset.heads.render import AMBIENT_LIGHT, HeadRenderer, crop_view, vertex_normals
    from vtfset.heads.standin import Part, load_standin
    from vtfset.heads.standin_detail import DetailDecoder, sample_uv_map, vertex_uv

    standin = load_standin()
    head = standin.head
    albedo = standin.albedo.colours(np.zeros((1, standin.albedo.basis.shape[-1]), np.float32))[0]
    uv = vertex_uv(head)
    skin = standin.vertex_part == Part.SKIN
    decoder = DetailDecoder()
    view = crop_view(np.asarray(config.camera), config.size)
    background = np.array(config.background, np.float32)
    shape = np.zeros((1, head.shape_basis.shape[-1]), np.float32)
    partial = out.with_name(out.stem + ".partial.mp4")
    with VideoWriter(partial, config.size, config.size, fps, crf=config.crf, preset=config.preset,
                     audio_rate=rate) as video, HeadRenderer(head.faces) as renderer:
        said = time.perf_counter()
        for i in range(len(arrays["pose"])):
            if time.perf_counter() - said >= PROGRESS_EVERY_S:
                log(f"rendered {i}/{len(arrays['pose'])} frames")
                said = time.perf_counter()
            pose, exp = arrays["pose"][i:i + 1], arrays["exp"][i:i + 1]
            vertices = head.vertices(shape, exp, pose)[0]
            displacement = sample_uv_map(decoder.decode(pose[:, JAW_ROTATION], exp, arrays["detail"][i:i + 1]), uv)[0]
            detailed = vertices + vertex_normals(vertices, head.faces) * (displacement * skin)[:, None]
            rendering = renderer.render(detailed, albedo, AMBIENT_LIGHT * 0.9, view)
            frame = rendering.rgb + background * (1 - rendering.mask[..., None])
            video.write(np.clip(frame, 0, 255).astype(np.uint8))
        video.audio(audio)
    os.replace(partial, out)
    return out
