"""The stand-in encoder's training data: renders of the stand-in head with known parameters.

The training set: the stand-in head (vtfset/heads/standin.py) with random identity, albedo,
expression, jaw, head pose, SH light and detail code, framed as the crop stage frames a face
(below), over textured backgrounds, then blurred, resampled, noised and JPEG-compressed as video
crops are. Sample i depends only on (seed, i), so the set does not depend on how many workers
render it. The set is cached as uint8 .npy under /tmp (never in the repository). Training is
standin_train.py, measuring standin_eval.py.

Framing. The crop stage's square is DECA's box: side = face-box side x 1.25, centre 0.12 x side
below the face box's centre; the encoder sees it resized to 224. RetinaFace's box on stand-in
renders was measured (40 renders, yaw up to 30 degrees) against the bounding box of the head's 68
landmarks: same centre x, centre 19.8 mm higher (std 3 mm), side 1.12 x the landmarks' mean side
(std 3%). Training crops use that box from each sample's posed landmarks, then jitter its side by
+-15% and its centre by +-10% of the side, as detector noise and smoothing do.

It says nothing about real faces: it learns the stand-in's parameters from the stand-in's renders.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from vtfset.encoder.contract import INPUT_SIZE, OUTPUTS
from vtfset.config import CropConfig
from vtfset.heads.layout import JAW_ROTATION, N_EXPRESSION, N_SHAPE
from vtfset.heads.standin import N_ALBEDO, STANDIN_ASSET, Part, load_standin
from vtfset.heads.standin_detail import N_DETAIL, DetailDecoder, sample_uv_map, vertex_uv
from vtfset.synth.scene import LightRange, background_texture, frame_background, sample_light


RENDER_VERSION = 1  # bump when the renders change, so stale caches are not reused
N_NAMED_EXPRESSIONS = 20  # the stand-in's first 20 expression components are named movements
INNER_FACE_LANDMARKS = slice(17, 68)  # brows, nose, eyes and mouth of the 68: FaceAlign's anchor, not the jaw line
# The measured relation of RetinaFace's box to the 68 landmarks' box (module docstring), metres.
FACE_BOX_RAISE_M = 0.0198
FACE_BOX_SIDE_RATIO = 1.12
# The encoder learns faces framed as the crop stage frames them by default (DECA's bbox mode); the
# pack records it, and the encode stage refuses a recipe that frames differently.
FRAMING = {"box_scale": CropConfig().box_scale, "centre_shift": CropConfig().centre_shift}


@dataclass(frozen=True)
class StandinTrainConfig:
    """Everything the renders and the training read; the shipped encoder uses these defaults."""

    seed: int = 1
    samples: int = 20000
    epochs: int = 8
    # Parameter distributions (wider than the synthetic corpus's, so that its frames lie inside).
    identity_std: float = 1.0  # shape and tex coefficients
    named_expression_std: float = 1.0  # the 20 named movements: FLAME's prior, in sigma units
    other_expression_std: float = 0.5
    detail_std: float = 0.6
    yaw_deg: float = 30.0  # uniform in +-yaw; pitch and roll likewise
    pitch_deg: float = 15.0
    roll_deg: float = 10.0
    jaw_open_rad: tuple[float, float] = (-0.03, 0.36)
    jaw_side_std_rad: float = 0.01  # sideways jaw play, as the corpus's: barely visible, so it stays small
    crop_scale_jitter: float = 0.15  # the crop's side is multiplied by 1 +- this
    crop_shift_jitter: float = 0.10  # its centre moves by +- this x its side
    # Image degradations, each applied with its own probability.
    resample: tuple[float, float] = (1.0, 2.5)  # shrink by this factor and enlarge back (a low-res source)
    blur_sigma: tuple[float, float] = (0.3, 1.2)
    noise_std: tuple[float, float] = (0.0, 6.0)  # grey levels
    jpeg_quality: tuple[int, int] = (35, 95)
    backgrounds_per_chunk: int = 12  # background textures are costly: each chunk of samples shares a few
    chunk: int = 200  # samples per rendering task (the unit of reproducibility is the sample, not the chunk)
    # Network (StandinNet's arguments).
    net_widths: tuple[int, ...] = (16, 24, 32, 64, 96, 128)
    net_hidden: int = 512
    net_residual: tuple[bool, bool] = (False, False)  # residual blocks at 28 and 14 pixels (tried for v2)
    # Training.
    batch: int = 64
    learning_rate: float = 2e-3
    weight_decay: float = 1e-4
    warmup_fraction: float = 0.03
    group_weights: tuple[tuple[str, float], ...] = (
        ("shape", 0.3), ("tex", 0.3), ("exp", 2.0), ("pose", 2.0), ("cam", 1.0), ("light", 0.3), ("detail", 0.1))
    # Auxiliary loss: the 68 landmarks of the predicted head (shape, exp, pose through the head's
    # differentiable skinning, projected with the predicted camera) against the true ones, in pixels
    # of the 224 crop (smooth L1, beta 1 px), weighted against the coefficient loss by this.
    landmark_weight: float = 0.0
    # Stage 2 (the v2 cascade, vtfset/encoder/standin_net.py): RefineNet on the face as FaceAlign
    # frames it from stage 1's pose and camera, predicting these groups again; 0 epochs: stage 1 alone.
    refine_epochs: int = 10
    refine_size: int = 192  # the aligned face's side in pixels (a multiple of 32)
    refine_margin: float = 1.25  # the aligned square's side, x the neutral landmarks' extent
    refine_group_weights: tuple[tuple[str, float], ...] = (("shape", 2.0), ("exp", 4.0), ("pose", 2.0))
    # Training moves the aligned square as stage 1's errors move it on unseen crops (median 3 pixels of
    # 224 and 2% of scale, docs/models.md): centre std in crop units, then log-scale std.
    refine_jitter: tuple[float, float] = (0.02, 0.025)
    threads: int = 2
    workers: int = 2  # rendering processes
    validation: int = 256  # held-out renders measured after each epoch (seed + 1)
    cache_dir: str = "/tmp/vtfset-standin-cache"
    head_asset: str = str(STANDIN_ASSET)  # the stand-in head the renders show (the pack's head)


def group_slices() -> dict[str, slice]:
    """Where each of the contract's outputs lies in the networks' one packed output vector."""
    slices, start = {}, 0
    for name, width in OUTPUTS.items():
        slices[name] = slice(start, start + width)
        start += width
    return slices


# ---------------------------------------------------------------------------------------------
# Sampling and rendering


def sample_parameters(rng: np.random.Generator, config: StandinTrainConfig) -> dict[str, np.ndarray]:
    """One sample's head parameters (contract layout, float64); cam is set later, from the framing."""
    exp_std = np.full(N_EXPRESSION, config.other_expression_std)
    exp_std[:N_NAMED_EXPRESSIONS] = config.named_expression_std
    angles = np.radians(rng.uniform(-1, 1, 3) * [config.pitch_deg, config.yaw_deg, config.roll_deg])
    pose = np.zeros(6)
    pose[:3] = Rotation.from_euler("xyz", angles).as_rotvec()  # the synthetic corpus's convention
    pose[3] = rng.uniform(*config.jaw_open_rad)
    pose[4:] = rng.normal(0, config.jaw_side_std_rad, 2)
    return {"shape": rng.normal(0, config.identity_std, N_SHAPE), "tex": rng.normal(0, config.identity_std, N_ALBEDO),
            "exp": rng.normal(0, exp_std), "pose": pose, "light": sample_light(rng, TRAINING_LIGHTS).reshape(27),
            "detail": rng.normal(0, config.detail_std, N_DETAIL)}


# A wider range than the corpus's (vtfset/synth/scene.py), so the encoder is not tied to one lighting.
TRAINING_LIGHTS = LightRange(ambient=(2.4, 3.8), key_x=(-0.9, 0.9), key_y=(-0.8, 0.4), key_z=(-0.9, -0.1),
                             higher_std=0.12, tint_std=0.08)


def deca_crop_camera(landmarks68: np.ndarray, rng: np.random.Generator, config: StandinTrainConfig) -> np.ndarray:
    """DECA's camera (s, tx, ty) of the crop the crop stage would take around these landmarks, jittered."""
    lo, hi = landmarks68[:, :2].min(0), landmarks68[:, :2].max(0)
    face_side = FACE_BOX_SIDE_RATIO * float(np.mean(hi - lo))
    centre = (lo + hi) / 2 + [0.0, FACE_BOX_RAISE_M - FRAMING['centre_shift'] * face_side]  # model y is up
    side = FRAMING['box_scale'] * face_side * (1 + rng.uniform(-1, 1) * config.crop_scale_jitter)
    centre = centre + rng.uniform(-1, 1, 2) * config.crop_shift_jitter * side
    # x_crop = s (X + tx) spans [-1, 1] over the side: s = 2 / side, and the centre maps to 0.
    return np.array([2 / side, -centre[0], -centre[1]])


def degrade(image: np.ndarray, rng: np.random.Generator, config: StandinTrainConfig) -> np.ndarray:
    """What a real crop goes through: a low-resolution source, defocus, sensor noise, compression."""
    size = image.shape[0]
    if rng.random() < 0.5:
        small = max(16, int(round(size / rng.uniform(*config.resample))))
        image = cv2.resize(cv2.resize(image, (small, small), interpolation=cv2.INTER_AREA), (size, size),
                           interpolation=cv2.INTER_LINEAR)
    if rng.random() < 0.5:
        image = cv2.GaussianBlur(image, (0, 0), rng.uniform(*config.blur_sigma))
    noisy = image + rng.standard_normal(image.shape, dtype=np.float32) * np.float32(rng.uniform(*config.noise_std))
    image = np.clip(noisy, 0, 255).astype(np.uint8)
    if rng.random() < 0.7:
        quality = int(rng.integers(config.jpeg_quality[0], config.jpeg_quality[1] + 1))
        _, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
        image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    return image


def _background(textures: list[np.ndarray], rng: np.random.Generator, size: int) -> np.ndarray:
    texture = textures[int(rng.integers(len(textures)))]
    pan = rng.uniform(-0.15, 0.15, 2) * texture.shape[1]
    image = frame_background(texture, pan, float(rng.uniform(0.7, 1.4)), (size, size)).astype(np.float64)
    return np.clip(image * rng.uniform(0.6, 1.4, 3), 0, 255)  # a different colour cast each time


def render_chunk(seed: int, start: int, count: int, config: StandinTrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """Samples start..start+count-1: images (count x 224 x 224 x 3 uint8) and labels (count x 364)."""
    from vtfset.heads.render import HeadRenderer, crop_view, vertex_normals  # loads pyrender and EGL: only here

    standin = load_standin(config.head_asset)
    head = standin.head
    uv, skin = vertex_uv(head), standin.vertex_part == Part.SKIN
    decoder = DetailDecoder()
    chunk_rng = np.random.default_rng(np.random.SeedSequence([seed, RENDER_VERSION, start, 1]))
    textures = [background_texture((INPUT_SIZE, INPUT_SIZE), chunk_rng) for _ in range(config.backgrounds_per_chunk)]
    rngs = [np.random.default_rng(np.random.SeedSequence([seed, RENDER_VERSION, start + k])) for k in range(count)]
    params = [sample_parameters(rng, config) for rng in rngs]
    batch = {name: np.stack([p[name] for p in params]) for name in ("shape", "tex", "exp", "pose", "detail")}
    # Skinning, detail maps and albedo run batched over the chunk: per sample they cost several times more.
    vertices = head.vertices(batch["shape"], batch["exp"], batch["pose"])
    landmarks = head.landmarks68.locate(vertices)
    displacement = sample_uv_map(decoder.decode(batch["pose"][:, JAW_ROTATION], batch["exp"], batch["detail"]), uv) * skin
    albedo = standin.albedo.colours(batch["tex"])
    images = np.zeros((count, INPUT_SIZE, INPUT_SIZE, 3), np.uint8)
    labels = np.zeros((count, sum(OUTPUTS.values())), np.float32)
    with HeadRenderer(head.faces) as renderer:
        for k, (rng, p) in enumerate(zip(rngs, params)):
            p["cam"] = deca_crop_camera(landmarks[k], rng, config)
            # Wrinkles move the skin along its normal, as in the synthetic corpus.
            detailed = vertices[k] + vertex_normals(vertices[k], head.faces) * displacement[k][:, None]
            rendering = renderer.render(detailed, albedo[k], p["light"], crop_view(p["cam"], INPUT_SIZE))
            # The rendering is premultiplied by its coverage (antialiased edges over black).
            frame = rendering.rgb + _background(textures, rng, INPUT_SIZE) * (1 - rendering.mask[..., None])
            images[k] = degrade(np.clip(frame, 0, 255).astype(np.uint8), rng, config)
            labels[k] = np.concatenate([p[name] for name in OUTPUTS])
    return images, labels


def _render_task(args: tuple[int, int, int, StandinTrainConfig]) -> tuple[int, np.ndarray, np.ndarray]:
    seed, start, count, config = args
    return (start, *render_chunk(seed, start, count, config))


def _render_worker_setup() -> None:
    # Mesa's software rasteriser starts a thread per core in every process; with several render
    # processes on a small machine one thread each is faster than contending.
    os.environ.setdefault("LP_NUM_THREADS", "1")


def render_set(n: int, seed: int, config: StandinTrainConfig, workers: int = 1,
               progress: Callable[[int, int], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """n renders from seed (images n x 224 x 224 x 3 uint8, labels n x 364 float32), in worker processes."""
    tasks = [(seed, start, min(config.chunk, n - start), config) for start in range(0, n, config.chunk)]
    images = np.zeros((n, INPUT_SIZE, INPUT_SIZE, 3), np.uint8)
    labels = np.zeros((n, sum(OUTPUTS.values())), np.float32)
    done = 0

    def keep(start: int, chunk_images: np.ndarray, chunk_labels: np.ndarray) -> None:
        nonlocal done
        images[start:start + len(chunk_images)], labels[start:start + len(chunk_labels)] = chunk_images, chunk_labels
        done += len(chunk_images)
        if progress is not None:
            progress(done, n)

    if workers <= 1 or len(tasks) == 1:
        for task in tasks:
            keep(*_render_task(task))
    else:
        # spawn, not fork: each process needs its own GL context, which does not survive a fork.
        with get_context("spawn").Pool(workers, initializer=_render_worker_setup) as pool:
            for result in pool.imap_unordered(_render_task, tasks):
                keep(*result)
    return images, labels


def cached_render_set(n: int, seed: int, config: StandinTrainConfig, workers: int = 1,
                      progress: Callable[[int, int], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """render_set, kept under config.cache_dir keyed by everything the renders depend on."""
    render_keys = {k: v for k, v in asdict(config).items()
                   if k not in ("seed", "samples", "epochs", "batch", "learning_rate", "weight_decay",
                                "warmup_fraction", "group_weights", "threads", "workers", "validation", "cache_dir",
                                "net_widths", "net_hidden", "net_residual", "landmark_weight")
                   and not k.startswith("refine_")}
    # The head's arrays are part of what a render depends on.
    render_keys["head_asset"] = hashlib.sha256(Path(config.head_asset).read_bytes()).hexdigest()
    key = hashlib.sha256(json.dumps([RENDER_VERSION, n, seed, render_keys], sort_keys=True).encode()).hexdigest()[:16]
    folder = Path(config.cache_dir)
    image_path, label_path = folder / f"renders-{key}-images.npy", folder / f"renders-{key}-labels.npy"
    if image_path.is_file() and label_path.is_file():
        return np.load(image_path, mmap_mode="r"), np.load(label_path)
    images, labels = render_set(n, seed, config, workers, progress)
    folder.mkdir(parents=True, exist_ok=True)
    for path, array in ((image_path, images), (label_path, labels)):
        partial = path.with_name(path.name + ".partial.npy")
        np.save(partial, array)
        os.replace(partial, path)
    return images, labels

