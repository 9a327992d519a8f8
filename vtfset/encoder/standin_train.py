"""Train the bundled stand-in encoder on the renders of standin_data.py and export it as a pack.

    vtfset models train-standin [--seed S] [--samples N] [--epochs E] [--out DIR]

Stage 1 (StandinNet) regresses the contract's outputs (vtfset/encoder/contract.py) from the crop,
every output dimension standardised by its spread over the training set and the groups weighted
(pose and camera most: their errors are what the pipeline is judged on); stage 2 (RefineNet) reads
the face that stage 1 aligns (face_align). Then ONNX with the contract's named outputs and a
dynamic batch, checked, written into the pack with the stand-in's detail decoder and head.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from vtfset.encoder.contract import INPUT_SIZE, OUTPUTS, check_model
from vtfset.packs import BUNDLED, load_pack, write_pack
from vtfset.heads.layout import N_EXPRESSION, N_SHAPE
from vtfset.heads.standin import STANDIN_ASSET, load_standin
from vtfset.heads.standin_detail import DETAIL_DECODER_ASSET

from .standin_data import FRAMING, INNER_FACE_LANDMARKS, StandinTrainConfig, cached_render_set, group_slices
from .standin_eval import accuracy, correlations

# torch is imported inside the functions that train or export: the render sets and measuring an ONNX
# encoder (standin_eval.py) need only onnxruntime.
PACK_VERSION = "2"
ENCODER_FILE = "standin_encoder_v2.onnx"
PACK_FILES = {"encoder": ENCODER_FILE, "detail_decoder": DETAIL_DECODER_ASSET.name, "head": STANDIN_ASSET.name}



@dataclass(frozen=True)
class TrainResult:
    onnx_path: Path
    seconds_rendering: float
    seconds_training: float
    history: list[dict]  # per epoch: loss and validation figures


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
    slices = group_slices()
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
    part = group_slices()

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
    return {name: values[:, part] for name, part in group_slices().items()}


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
    truth = {name: held_labels[:, part] for name, part in group_slices().items()}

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



def config_from_args(seed: int | None, samples: int | None, epochs: int | None,
                     refine_epochs: int | None = None) -> StandinTrainConfig:
    """The default recipe with any of seed, samples, epochs (stage 1), refine_epochs (stage 2)
    overridden (the command line's options)."""
    changes = {k: v for k, v in (("seed", seed), ("samples", samples), ("epochs", epochs),
                                 ("refine_epochs", refine_epochs)) if v is not None}
    return replace(StandinTrainConfig(), **changes)

