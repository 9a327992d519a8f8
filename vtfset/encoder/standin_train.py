"""Train the bundled stand-in encoder on renders of the stand-in head, and measure it.

    vtfset models train-standin [--seed S] [--samples N] [--epochs E] [--out DIR]

1. Render a training set: the stand-in head (vtfset/heads/standin.py) with random identity, albedo,
   expression, jaw, head pose, SH light and detail code, framed as the crop stage frames a face
   (below), over textured backgrounds, then blurred, resampled, noised and JPEG-compressed as
   video crops are. Sample i depends only on (seed, i), so the set does not depend on how many
   workers render it. The set is cached as uint8 .npy under /tmp (never in the repository).
2. Regress the contract's outputs (vtfset/encoder/contract.py) with StandinNet, every output
   dimension standardised by its spread over the training set and the groups weighted (pose and
   camera most: their errors are what the pipeline is judged on).
3. Export ONNX with the contract's named outputs and a dynamic batch, and check it.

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
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from vtfset.encoder.contract import INPUT_SIZE, OUTPUTS, Encoder, check_model
from vtfset.config import CropConfig
from vtfset.encoder.packs import BUNDLED, load_pack, write_pack
from vtfset.heads.layout import GLOBAL_ROTATION, JAW_ROTATION, N_EXPRESSION, N_SHAPE
from vtfset.heads.standin import N_ALBEDO, STANDIN_ASSET, Part, load_standin
from vtfset.heads.standin_detail import N_DETAIL, DetailDecoder, sample_uv_map, vertex_uv
from vtfset.synth.scene import LightRange, background_texture, frame_background, sample_light

# torch is imported inside the functions that train or export: measuring an ONNX encoder
# (evaluate_encoder) needs only onnxruntime.

RENDER_VERSION = 1  # bump when the renders change, so stale caches are not reused
PACK_VERSION = "2"
ENCODER_FILE = "standin_encoder_v2.onnx"
PACK_FILES = {"encoder": ENCODER_FILE, "detail_decoder": "standin_detail_v1.onnx", "head": STANDIN_ASSET.name}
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


# ---------------------------------------------------------------------------------------------
# Training and export


@dataclass(frozen=True)
class TrainResult:
    onnx_path: Path
    seconds_rendering: float
    seconds_training: float
    history: list[dict]  # per epoch: loss and validation figures


def _group_slices() -> dict[str, slice]:
    slices, start = {}, 0
    for name, width in OUTPUTS.items():
        slices[name] = slice(start, start + width)
        start += width
    return slices


def seed_torch(seed: int, threads: int) -> None:
    """Make torch's CPU training repeatable: fixed seeds, deterministic kernels, a fixed thread count."""
    import torch

    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(threads)


def _fit(parameters: object, n: int, config: StandinTrainConfig, epochs: int,
         batch_loss: Callable[[np.ndarray], object], evaluate: Callable[[], dict] | None,
         train_mode: Callable[[bool], None], log: Callable[[str], None]) -> list[dict]:
    """The optimisation both stages share: AdamW, one-cycle learning rate, seeded shuffles of n
    samples in batches of config.batch; batch_loss(indices) is one batch's loss."""
    import torch

    optimiser = torch.optim.AdamW(parameters, lr=config.learning_rate, weight_decay=config.weight_decay)
    steps_per_epoch = max(1, n // config.batch)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, config.learning_rate,
                                                   total_steps=steps_per_epoch * epochs,
                                                   pct_start=config.warmup_fraction)
    order_rng = torch.Generator().manual_seed(config.seed)
    history = []
    for epoch in range(epochs):
        train_mode(True)
        started, total = time.perf_counter(), 0.0
        order = torch.randperm(n, generator=order_rng)
        for step in range(steps_per_epoch):
            # Sorted indices read the (memory-mapped) cache in order; the batch's content is what matters.
            loss = batch_loss(torch.sort(order[step * config.batch:(step + 1) * config.batch]).values.numpy())
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
            total += loss.item()
        entry = {"epoch": epoch + 1, "loss": total / steps_per_epoch, "seconds": time.perf_counter() - started}
        if evaluate is not None:
            train_mode(False)
            entry.update(evaluate())
        history.append(entry)
        log(" ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in entry.items()))
    train_mode(False)
    return history


def _batch_images(images: np.ndarray, index: np.ndarray | slice) -> object:
    import torch

    return torch.from_numpy(np.ascontiguousarray(images[index])).permute(0, 3, 1, 2).float() / 255


def _dimension_weights(group_weights: tuple[tuple[str, float], ...], groups: tuple[str, ...]) -> object:
    """Per output dimension of `groups` (concatenated): its group's weight shared by the group's
    dimensions (0 for a group without one)."""
    import torch

    weight = dict(group_weights)
    return torch.cat([torch.full((OUTPUTS[name],), weight.get(name, 0.0) / OUTPUTS[name]) for name in groups])


def train_net(images: np.ndarray, labels: np.ndarray, config: StandinTrainConfig,
              validate: Callable[[object], dict] | None = None,
              log: Callable[[str], None] = print) -> tuple[object, list[dict]]:
    """Train StandinNet (stage 1) on (images, labels); returns the ExportedEncoder (eval mode) and the history."""
    import torch

    from vtfset.encoder.standin_net import ExportedEncoder, StandinNet

    seed_torch(config.seed, config.threads)
    target = torch.from_numpy(np.asarray(labels, dtype=np.float32))
    mean, std = target.mean(0), target.std(0).clamp_min(1e-6)
    weights = _dimension_weights(config.group_weights, tuple(OUTPUTS))
    net = StandinNet(config.net_widths, config.net_hidden, config.net_residual)
    model = ExportedEncoder(net, mean, std)
    landmarks = _landmark_loss(mean, std, config.head_asset) if config.landmark_weight > 0 else None

    def batch_loss(index: np.ndarray) -> torch.Tensor:
        predicted = net(_batch_images(images, index))
        z = (target[index] - mean) / std
        # Smooth L1 on standardised values: close to L1 (the medians we report) without its kink at 0.
        errors = torch.nn.functional.smooth_l1_loss(predicted, z, reduction="none", beta=0.5)
        loss = (errors * weights).sum(1).mean()
        if landmarks is not None:
            loss = loss + config.landmark_weight * landmarks(predicted, target[index])
        return loss

    history = _fit(net.parameters(), len(images), config, config.epochs, batch_loss,
                   None if validate is None else lambda: validate(model), net.train, log)
    return model.eval(), history


def face_align(config: StandinTrainConfig) -> object:
    """FaceAlign for config's head: anchored on the centroid of its neutral inner-face landmarks, the
    square's side config.refine_margin x the landmarks' extent."""
    import torch

    from vtfset.encoder.standin_net import FaceAlign

    head = load_standin(config.head_asset).head
    vertices = head.vertices(np.zeros((1, N_SHAPE)), np.zeros((1, N_EXPRESSION)), np.zeros((1, 6)))
    landmarks = head.landmarks68.locate(vertices)[0]
    root = head.joint_regressor[0] @ vertices[0]
    extent = float(np.mean(landmarks[:, :2].max(0) - landmarks[:, :2].min(0)))
    return FaceAlign(torch.from_numpy(landmarks[INNER_FACE_LANDMARKS].mean(0)), torch.from_numpy(root),
                     0.5 * config.refine_margin * extent, config.refine_size)


def train_refiner(images: np.ndarray, labels: np.ndarray, stage1: object, config: StandinTrainConfig,
                  validate: Callable[[object], dict] | None = None,
                  log: Callable[[str], None] = print) -> tuple[object, list[dict]]:
    """Train RefineNet (stage 2) on faces aligned by the trained stage 1's own pose and camera;
    returns the CascadeEncoder (eval mode) and the history."""
    import torch

    from vtfset.encoder.standin_net import CascadeEncoder, RefineNet

    seed_torch(config.seed, config.threads)
    first = _torch_predict(stage1, images)
    first_pose = torch.from_numpy(first["pose"].astype(np.float32))
    first_cam = torch.from_numpy(first["cam"].astype(np.float32))
    slices = _group_slices()
    groups = tuple(name for name in OUTPUTS if name in dict(config.refine_group_weights))
    columns = [slices[name] for name in groups]
    target = torch.from_numpy(np.concatenate([np.asarray(labels[:, c], np.float32) for c in columns], 1))
    mean, std = target.mean(0), target.std(0).clamp_min(1e-6)
    weights = _dimension_weights(config.refine_group_weights, groups)
    align = face_align(config)
    net = RefineNet(config.refine_size, target.shape[1], config.net_widths, config.net_hidden)
    model = CascadeEncoder(stage1, align, net, groups, mean, std, first_pose.mean(0), first_pose.std(0).clamp_min(1e-6))
    jitter_std = torch.tensor([config.refine_jitter[0], config.refine_jitter[0], config.refine_jitter[1]])
    jitter_rng = torch.Generator().manual_seed(config.seed + 1)

    def batch_loss(index: np.ndarray) -> torch.Tensor:
        jitter = torch.randn(len(index), 3, generator=jitter_rng) * jitter_std
        face = align(_batch_images(images, index), first_pose[index], first_cam[index], jitter)
        predicted = net(face, model.context(first_pose[index]))
        errors = torch.nn.functional.smooth_l1_loss(predicted, (target[index] - mean) / std, reduction="none", beta=0.5)
        return (errors * weights).sum(1).mean()

    history = _fit(net.parameters(), len(images), config, config.refine_epochs, batch_loss,
                   None if validate is None else lambda: validate(model), net.train, log)
    return model.eval(), history


def _landmark_loss(mean: object, std: object, head_asset: str) -> Callable[[object, object], object]:
    """loss(predicted standardised outputs, true outputs): mean smooth L1 distance (224-crop pixels)
    between the 68 landmarks of the predicted and of the true head, each posed and projected with
    its own camera. It weighs each coefficient by how far it moves what the image shows."""
    import torch

    from vtfset.heads.camera import project_orthographic

    head = load_standin(head_asset).head
    part = _group_slices()

    def points(values: torch.Tensor) -> torch.Tensor:
        v = values.double()
        vertices = head.vertices_torch(v[:, part["shape"]], v[:, part["exp"]], v[:, part["pose"]])
        return project_orthographic(head.landmarks68.locate_torch(vertices), v[:, part["cam"]])[..., :2]

    def loss(predicted: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            goal = points(true)
        distance = (points(predicted * std + mean) - goal) * (INPUT_SIZE / 2)
        return torch.nn.functional.smooth_l1_loss(distance, torch.zeros_like(distance), beta=1.0).float()

    return loss


def export_onnx(model: object, path: Path) -> Path:
    """Write the ExportedEncoder as ONNX (opset 17, dynamic batch, the contract's names) and check it."""
    import torch

    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    names = list(OUTPUTS)
    torch.onnx.export(model, (torch.zeros(2, 3, INPUT_SIZE, INPUT_SIZE),), str(partial), input_names=["image"],
                      output_names=names, dynamic_axes={name: {0: "N"} for name in ["image", *names]},
                      opset_version=17, dynamo=False)
    report = check_model(partial)
    if not report.ok:
        raise RuntimeError(f"the exported stand-in encoder misses the contract:\n{report.text()}")
    os.replace(partial, path)
    return path


def _torch_predict(model: object, images: np.ndarray, batch: int = 128) -> dict[str, np.ndarray]:
    import torch

    parts = []
    with torch.no_grad():
        for start in range(0, len(images), batch):
            parts.append(np.concatenate([t.numpy() for t in model(_batch_images(images, slice(start, start + batch)))], 1))
    values = np.concatenate(parts)
    return {name: values[:, part] for name, part in _group_slices().items()}


def train_standin(config: StandinTrainConfig = StandinTrainConfig(), out: Path | None = None,
                  log: Callable[[str], None] = print) -> TrainResult:
    """The whole recipe: render (or reuse the cached renders), train, export to out/ENCODER_FILE.

    With out = None the encoder goes into the bundled pack (vtfset/assets) and pack.toml is rewritten;
    with another folder the stand-in pack's other files are copied there, so it is a complete pack.
    """
    started = time.perf_counter()
    images, labels = cached_render_set(config.samples, config.seed, config, config.workers,
                                       progress=_progress(log, "training renders"))
    held_images, held_labels = cached_render_set(config.validation, config.seed + 1, config, config.workers)
    rendered = time.perf_counter()
    log(f"renders: {config.samples} training + {config.validation} validation in {rendered - started:.0f} s "
        f"(cache {config.cache_dir})")
    truth = {name: held_labels[:, part] for name, part in _group_slices().items()}

    def validate(model: object) -> dict:
        predicted = _torch_predict(model, held_images)
        figures = {**accuracy(predicted, truth), **correlations(predicted, truth)}
        return {k: figures[k] for k in ("rotation_median_deg", "jaw_median_deg", "exp_mae", "exp_mae_named",
                                        "exp_corr", "shape_mae", "shape_corr", "detail_corr", "cam_scale_rel_median")}

    log("stage 1: StandinNet on the crops as they come")
    model, history = train_net(images, labels, config, validate=validate, log=log)
    if config.refine_epochs > 0:
        log("stage 2: RefineNet on the faces stage 1 aligns")
        model, refined = train_refiner(images, labels, model, config, validate=validate, log=log)
        history += [{**entry, "stage": 2} for entry in refined]
    trained = time.perf_counter()
    root = BUNDLED["standin"] if out is None else Path(out)
    path = export_onnx(model, root / ENCODER_FILE)
    if out is not None:
        # The pack's head is the head its encoder learnt from; the detail decoder is the bundled one.
        sources = {"head": Path(config.head_asset), "detail_decoder": BUNDLED["standin"] / PACK_FILES["detail_decoder"]}
        for role, source in sources.items():
            if not (root / PACK_FILES[role]).exists():
                (root / PACK_FILES[role]).write_bytes(source.read_bytes())
    if (root / "pack.toml").is_file() and "encoder_int8" in load_pack(root, verify=False, need=()).files:
        # An int8 encoder quantised from the old weights would no longer match the new encoder.
        log(f"the pack's int8 encoder was quantised from the previous weights: it is left out of pack.toml; "
            f"run `vtfset models quantize {root} --crops WORKSPACE` to make a new one")
    files = dict(PACK_FILES)
    if (root / "pack.toml").is_file() and "mesh_embedding" in load_pack(root, verify=False, need=()).files:
        files["mesh_embedding"] = load_pack(root, verify=False, need=()).path("mesh_embedding").name  # same head
    write_pack(root, kind="standin", name="standin", version=PACK_VERSION, files=files, framing=FRAMING)
    log(f"training: {config.epochs} epochs in {trained - rendered:.0f} s; wrote {path} "
        f"({path.stat().st_size / 1e6:.1f} MB) and {root / 'pack.toml'}")
    return TrainResult(path, rendered - started, trained - rendered, history)


def _progress(log: Callable[[str], None], what: str) -> Callable[[int, int], None]:
    last = [0.0]
    started = time.perf_counter()

    def report(done: int, total: int) -> None:
        now = time.perf_counter()
        if now - last[0] > 30 or done == total:
            last[0] = now
            log(f"{what}: {done}/{total} ({now - started:.0f} s)")

    return report


# ---------------------------------------------------------------------------------------------
# Accuracy


def rotation_error_deg(predicted: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Geodesic angle (degrees) between axis-angle rotations, N x 3 each."""
    relative = Rotation.from_rotvec(predicted).inv() * Rotation.from_rotvec(true)
    return np.degrees(relative.magnitude())


def accuracy(predicted: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> dict:
    """Errors of predicted against true parameters (dicts of N x width arrays, the contract's groups)."""
    rotation = rotation_error_deg(predicted["pose"][:, GLOBAL_ROTATION], truth["pose"][:, GLOBAL_ROTATION])
    jaw = rotation_error_deg(predicted["pose"][:, JAW_ROTATION], truth["pose"][:, JAW_ROTATION])
    scale = np.abs(predicted["cam"][:, 0] / truth["cam"][:, 0] - 1)
    # Translation error in pixels of the 224 crop: a model-space shift d moves the image by s d x 112.
    shift = np.linalg.norm(predicted["cam"][:, 1:] - truth["cam"][:, 1:], axis=1)
    shift_px = shift * truth["cam"][:, 0] * INPUT_SIZE / 2
    return {
        "n": int(len(rotation)),
        "rotation_median_deg": float(np.median(rotation)), "rotation_p90_deg": float(np.percentile(rotation, 90)),
        "jaw_median_deg": float(np.median(jaw)), "jaw_p90_deg": float(np.percentile(jaw, 90)),
        "exp_mae": float(np.mean(np.abs(predicted["exp"] - truth["exp"]))),
        "exp_mae_named": float(np.mean(np.abs(predicted["exp"][:, :N_NAMED_EXPRESSIONS] -
                                              truth["exp"][:, :N_NAMED_EXPRESSIONS]))),
        "shape_mae": float(np.mean(np.abs(predicted["shape"] - truth["shape"]))),
        "cam_scale_rel_median": float(np.median(scale)), "cam_scale_rel_p90": float(np.percentile(scale, 90)),
        "cam_shift_px_median": float(np.median(shift_px)), "cam_shift_px_p90": float(np.percentile(shift_px, 90)),
        "detail_mae": float(np.mean(np.abs(predicted["detail"] - truth["detail"]))),
    }


def expression_vertex_error_mm(exp: np.ndarray, truth: dict[str, np.ndarray], head_asset: str | Path = STANDIN_ASSET
                               ) -> float:
    """Mean per-vertex distance (mm) over the skin between the head with expression exp and with the
    true one, everything else true and the head unrotated: the expression's error alone."""
    standin = load_standin(head_asset)
    skin = standin.vertex_part == Part.SKIN
    pose = truth["pose"].copy()
    pose[:, :3] = 0
    true_vertices = standin.head.vertices(truth["shape"], truth["exp"], pose)[:, skin]
    vertices = standin.head.vertices(truth["shape"], exp, pose)[:, skin]
    return float(np.linalg.norm(vertices - true_vertices, axis=2).mean() * 1000)


def evaluate_encoder(pack_or_onnx_path: str | Path = "standin", n: int = 500, seed: int = 1000,
                     config: StandinTrainConfig = StandinTrainConfig(), workers: int = 1) -> dict:
    """Accuracy of an encoder (a pack reference or an .onnx file) on n fresh renders from seed.

    Use a seed the encoder was not trained on (training uses config.seed and config.seed + 1).
    """
    path = Path(pack_or_onnx_path)
    onnx_path = path if path.suffix == ".onnx" else load_pack(pack_or_onnx_path).path("encoder")
    images, labels = render_set(n, seed, config, workers)
    encoder = Encoder.load(onnx_path, threads=config.threads)
    parts = [encoder(np.ascontiguousarray(images[s:s + 64].transpose(0, 3, 1, 2), dtype=np.float32) / 255)
             for s in range(0, n, 64)]
    predicted = {name: np.concatenate([p[name] for p in parts]) for name in OUTPUTS}
    truth = {name: labels[:, part] for name, part in _group_slices().items()}
    figures = accuracy(predicted, truth)
    figures["exp_vertex_mm"] = expression_vertex_error_mm(predicted["exp"], truth, config.head_asset)
    # The same for a constant guess of no expression: what the encoder's figure is to be read against.
    figures["exp_vertex_mm_if_zero"] = expression_vertex_error_mm(np.zeros_like(truth["exp"]), truth,
                                                                  config.head_asset)
    figures.update(constant_mean_figures(truth))
    figures.update(correlations(predicted, truth))
    figures.update(encoder=str(onnx_path), seed=seed)
    return figures


def constant_mean_figures(truth: dict[str, np.ndarray]) -> dict[str, float]:
    """The mean absolute errors of guessing the truth's mean for every render: the level an encoder
    that saw nothing would reach (read each encoder figure against it)."""
    def mae(values: np.ndarray) -> float:
        return float(np.mean(np.abs(values - values.mean(0))))

    return {"exp_mae_constant": mae(truth["exp"]), "exp_mae_named_constant": mae(truth["exp"][:, :N_NAMED_EXPRESSIONS]),
            "shape_mae_constant": mae(truth["shape"]), "detail_mae_constant": mae(truth["detail"])}


def correlations(predicted: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> dict[str, float]:
    """Mean over a group's dimensions of the correlation of output and truth (1: recovered, 0: not seen)."""
    def mean_correlation(name: str, columns: slice = slice(None)) -> float:
        p, t = predicted[name][:, columns], truth[name][:, columns]
        p, t = p - p.mean(0), t - t.mean(0)
        r = (p * t).sum(0) / np.sqrt((p * p).sum(0) * (t * t).sum(0)).clip(1e-12)
        return float(np.mean(r))

    return {"exp_corr": mean_correlation("exp"), "exp_named_corr": mean_correlation("exp", slice(N_NAMED_EXPRESSIONS)),
            "exp_other_corr": mean_correlation("exp", slice(N_NAMED_EXPRESSIONS, None)),
            "shape_corr": mean_correlation("shape"), "shape_first10_corr": mean_correlation("shape", slice(10)),
            "detail_corr": mean_correlation("detail")}


def config_from_args(seed: int | None, samples: int | None, epochs: int | None,
                     refine_epochs: int | None = None) -> StandinTrainConfig:
    """The default recipe with any of seed, samples, epochs (stage 1), refine_epochs (stage 2)
    overridden (the command line's options)."""
    changes = {k: v for k, v in (("seed", seed), ("samples", samples), ("epochs", epochs),
                                 ("refine_epochs", refine_epochs)) if v is not None}
    return replace(StandinTrainConfig(), **changes)
