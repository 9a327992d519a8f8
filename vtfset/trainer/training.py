"""Training: stage `vqvae` (the motion VQ-VAEs), then stage `transformer` (the predictors, with the
VQ-VAEs frozen). Every `checkpoint_every` epochs (each, by default) and the last end with a
checkpoint; a run that was interrupted resumes from the last one and reaches the same final weights as an uninterrupted run, because every epoch starts by
reseeding all random streams from (seed, stage, epoch): what happens inside an epoch does not
depend on whether the process was restarted before it.

    model_path = train("shards/", load_config("tiny"), "runs/tiny", log=print)
"""

from __future__ import annotations

import json
import resource
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import torch
from torch import nn

from vtfset.trainer import checkpoint
from vtfset.trainer.config import OptimConfig, TrainConfig
from vtfset.trainer.data import Normaliser, group_balanced, load_clips, stream_groups, without_detail_identity
from vtfset.trainer.errors import TrainerError
from vtfset.trainer.model import Talker

StepHook = Callable[[str, int, int], None]  # (stage, epoch, step) after each optimiser step
PROGRESS_EVERY_S = 30.0  # a progress line inside long epochs (the paper config's take minutes)


def pick_device(name: str | None = None) -> torch.device:
    """The device named (checked against what this torch build has), else CUDA when present."""
    if not name:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise TrainerError(f"--device {name!r}: not a torch device (expected cpu, cuda or cuda:N)") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise TrainerError(f"--device {name}: this torch build sees no CUDA device "
                               f"(torch {torch.__version__}); use --device cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise TrainerError(f"--device {name}: there are {torch.cuda.device_count()} CUDA device(s)")
    elif device.type != "cpu":
        raise TrainerError(f"--device {name}: vtfset trains on cpu or cuda, not {device.type}")
    return device


def train(samples_or_shards: str | Path | Iterable[dict], config: TrainConfig, out_dir: str | Path,
          log: Callable[[str], None] = print, on_step: StepHook | None = None,
          device: str | None = None) -> Path:
    """Train (or resume) a run in out_dir; returns the path of the final weights, out_dir/model.pt.

    samples_or_shards: a shard root (its train/ split is read) or in-memory samples (those of split
    train). on_step is called after every optimiser step (tests use it to interrupt training).
    """
    run = Path(out_dir)
    # Nothing is written until the device, the run folder and the data are known good: a refused
    # start leaves no run folder that would block the corrected rerun.
    dev = pick_device(device)
    checkpoint.check_run_config(run, config)
    clips = load_clips(samples_or_shards, "train", config.features)
    checkpoint.write_run_config(run, config)
    if config.detail_identity_removed:
        clips = without_detail_identity(clips)
    normaliser = Normaliser.fit(clips)
    prepared = [(normaliser.motion(c.motion), normaliser.mel(c.mel)) for c in clips]
    torch.manual_seed(config.seed)
    model = Talker(config, normaliser).to(dev)
    frames = sum(c.frames for c in clips)
    log(f"train {config.name}: {len(clips)} clips, {frames} frames ({frames / config.features.fps / 60:.1f} min) "
        f"of {len({c.subject for c in clips})} subjects, device {dev}"
        f"{' (bfloat16 autocast)' if _amp(dev, config) else ''}, run {run}")

    if checkpoint.latest(run, "transformer") is None:  # a transformer checkpoint holds the finished VQ-VAEs too
        _run_stage("vqvae", model, prepared, config, config.vqvae_optim, run, dev, log, on_step)
    _run_stage("transformer", model, prepared, config, config.transformer_optim, run, dev, log, on_step)
    final = run / "model.pt"
    checkpoint.save(final, {"model": {k: v.cpu() for k, v in model.state_dict().items()}})
    log(f"train {config.name}: final weights {final}")
    return final


def _amp(device: torch.device, config: TrainConfig) -> bool:
    return device.type == "cuda" and config.amp


def _epoch_seed(config: TrainConfig, stage: str, epoch: int) -> int:
    return (config.seed * 1_000_003 + checkpoint.STAGES.index(stage) * 10_007 + epoch) % 2**63


def _parameters(model: Talker, stage: str) -> list[nn.Parameter]:
    modules = model.vqvaes if stage == "vqvae" else model.predictors
    return [p for p in modules.parameters() if p.requires_grad]


def _run_stage(stage: str, model: Talker, prepared: list[tuple[np.ndarray, np.ndarray]], config: TrainConfig,
               optim: OptimConfig, run: Path, device: torch.device, log: Callable[[str], None],
               on_step: StepHook | None) -> None:
    optimiser = torch.optim.AdamW(_parameters(model, stage), lr=optim.learning_rate, weight_decay=optim.weight_decay)
    start = 0
    found = checkpoint.latest(run, stage)
    if found is not None:
        start, path = found
        state = checkpoint.load(path)
        if not isinstance(state, dict) or not isinstance(state.get("model"), dict):
            raise TrainerError(f"{path}: checkpoint does not fit this run's config (a {type(state).__name__}, "
                               "not a checkpoint's dict)")
        try:
            model.load_state_dict(state["model"])
            optimiser.load_state_dict(state["optimizer"])
        except (KeyError, IndexError, RuntimeError, ValueError, TypeError) as e:
            raise TrainerError(f"{path}: checkpoint does not fit this run's config ({str(e).splitlines()[0]})") from None
        log(f"{stage}: resuming after epoch {start} from {path}")
    if start >= optim.epochs:
        return
    if stage == "transformer":
        model.vqvaes.requires_grad_(False)
    stage_started, steps_done, total_steps = time.perf_counter(), 0, None
    for epoch in range(start, optim.epochs):
        seed = _epoch_seed(config, stage, epoch)
        torch.manual_seed(seed)
        rng = np.random.default_rng(seed)
        for group in optimiser.param_groups:
            decay = optim.lr_gamma ** (epoch // optim.lr_step_epochs) if optim.lr_step_epochs else 1.0
            group["lr"] = optim.learning_rate * decay
        batches = (_vqvae_batches if stage == "vqvae" else _transformer_batches)(model, prepared, config, rng, device)
        if total_steps is None:
            total_steps = len(batches) * (optim.epochs - start)
        epoch_started = last_progress = time.perf_counter()
        sums: dict[str, float] = {}
        windows = 0
        model.train()
        model.vqvaes.train(stage == "vqvae")  # frozen VQ-VAEs stay in eval mode (no dropout, no code updates)
        for vq in model.vqvaes.values():
            vq.quantizer.reset_usage()
        last_z = {}
        for step, batch in enumerate(batches):
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=_amp(device, config)):
                losses, z_e = (_vqvae_loss if stage == "vqvae" else _transformer_loss)(model, batch, config)
            total = sum(losses.values())
            if not torch.isfinite(total.detach()):  # a step on it would make every weight NaN
                raise TrainerError(f"{run}: {stage} epoch {epoch + 1} step {step + 1}: the loss is "
                                   f"{float(total.detach())} ({', '.join(f'{k} {float(v.detach()):.4g}' for k, v in losses.items())}); "
                                   "training stopped before the step, the checkpoints so far are intact "
                                   "(a lower learning rate, or data the shards validate, usually cures it)")
            optimiser.zero_grad(set_to_none=True)
            total.backward()
            if optim.grad_clip:
                nn.utils.clip_grad_norm_(_parameters(model, stage), optim.grad_clip)
            optimiser.step()
            last_z = z_e
            for name, value in losses.items():
                sums[name] = sums.get(name, 0.0) + float(value.detach())
            windows += batch["windows"]
            steps_done += 1
            if time.perf_counter() - last_progress > PROGRESS_EVERY_S:
                last_progress = time.perf_counter()
                eta = (last_progress - stage_started) / steps_done * (total_steps - steps_done)
                log(f"{stage} epoch {epoch + 1}/{optim.epochs} step {step + 1}/{len(batches)}: "
                    + ", ".join(f"{k} {v / (step + 1):.4g}" for k, v in sorted(sums.items()))
                    + f" | {windows / (last_progress - epoch_started):.0f} windows/s, ETA {_duration(eta)}")
            if on_step is not None:
                on_step(stage, epoch, step)
        seconds = time.perf_counter() - epoch_started
        means = {name: value / max(len(batches), 1) for name, value in sums.items()}
        record = {"stage": stage, "epoch": epoch + 1, "epochs": optim.epochs, **means,
                  "windows_per_s": windows / max(seconds, 1e-9), "seconds": seconds, "peak_memory_mb": _peak_mb(device)}
        if stage == "vqvae":
            for name, vq in model.vqvaes.items():
                used, perplexity = vq.quantizer.usage_stats()
                record[f"{name}_codes_used"], record[f"{name}_perplexity"] = used, perplexity
                if config.vqvae.dead_code_reset and name in last_z and epoch + 1 < optim.epochs:
                    record[f"{name}_codes_reset"] = vq.quantizer.reset_dead_codes(last_z[name])
        elapsed = time.perf_counter() - stage_started
        eta = elapsed / steps_done * (total_steps - steps_done) if steps_done else 0.0
        if (epoch + 1) % optim.checkpoint_every == 0 or epoch + 1 == optim.epochs:
            checkpoint.save(checkpoint.checkpoint_path(run, stage, epoch + 1), {
                "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
                "optimizer": optimiser.state_dict(), "stage": stage, "epoch": epoch + 1,
                # Kept for inspection only: each epoch reseeds from (seed, stage, epoch), so resuming
                # needs no saved random state.
                "rng_torch": torch.get_rng_state()})
        with open(run / "train-log.jsonl", "a") as f:
            f.write(json.dumps(record, sort_keys=True) + "\n")
        log(_progress_line(record, eta))


def _progress_line(record: dict, eta: float) -> str:
    skip = {"stage", "epoch", "epochs", "windows_per_s", "seconds", "peak_memory_mb"}
    parts = [f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in sorted(record.items()) if k not in skip]
    return (f"{record['stage']} epoch {record['epoch']}/{record['epochs']}: {', '.join(parts)} | "
            f"{record['windows_per_s']:.0f} windows/s, peak memory {record['peak_memory_mb']:.0f} MB, "
            f"ETA {_duration(eta)}")


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 60}m{seconds % 60:02d}s"


def _peak_mb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports kilobytes


def _batched(arrays: dict[str, torch.Tensor], batch_size: int, rng: np.random.Generator, per_example_windows: int,
             device: torch.device) -> list[dict]:
    count = len(next(iter(arrays.values())))
    order = torch.from_numpy(rng.permutation(count))
    batches = []
    for a in range(0, count, batch_size):
        pick = order[a:a + batch_size]
        batch = {name: value[pick].to(device) for name, value in arrays.items()}
        batch["windows"] = len(pick) * per_example_windows
        batches.append(batch)
    return batches


def _vqvae_batches(model: Talker, prepared, config: TrainConfig, rng: np.random.Generator,
                   device: torch.device) -> list[dict]:
    """Windows of w frames at a random phase per clip and epoch (so every frame offset is seen)."""
    w = config.window
    windows = []
    for motion, _ in prepared:
        offset = int(rng.integers(w)) if len(motion) >= 2 * w else 0
        count = (len(motion) - offset) // w
        if count > 0:
            windows.append(motion[offset:offset + count * w].reshape(count, w, -1))
    if not windows:
        raise TrainerError(f"no clip has a full window of {w} frames")
    return _batched({"motion": torch.from_numpy(np.concatenate(windows))}, config.vqvae_optim.batch_size, rng, 1,
                    device)


def _vqvae_loss(model: Talker, batch: dict, config: TrainConfig) -> tuple[dict[str, torch.Tensor], dict]:
    losses, z_e = {}, {}
    for name, s in model.streams.items():
        x = batch["motion"][..., s]
        vq = model.vqvaes[name]
        z = vq.encode(x)
        z_q, vq_loss, _ = vq.quantizer(z)
        reconstruction = vq.decode(z_q)
        losses[f"{name}_rec"] = group_balanced(torch.abs(reconstruction.float() - x), stream_groups(s))
        losses[f"{name}_vq"] = vq_loss.float()
        z_e[name] = z.detach()
    return losses, z_e


@torch.no_grad()
def _transformer_batches(model: Talker, prepared, config: TrainConfig, rng: np.random.Generator,
                         device: torch.device) -> list[dict]:
    """Teacher-forcing examples: (next audio, previous latents) -> (next motion, next latents).

    Windows start at a random phase o per clip and epoch. For the window transformer an example is
    window k's latents and window k+1's audio; the first window of a clip (o = 0) is predicted from
    the latents of rest, as inference starts. For the frame-causal ablation an example is a segment
    of frame_context frames with the latents shifted by one frame.
    """
    w = config.window
    length = w if config.model == "window" else config.frame_context
    model.vqvaes.eval()
    names = list(model.streams)
    rest = {name: model.rest_latents(name).cpu() for name in names}
    columns: dict[str, list[torch.Tensor]] = {"audio": [], "motion": []}
    for name in names:
        columns[f"{name}_previous"], columns[f"{name}_target"] = [], []
    for motion, mel in prepared:
        offset = int(rng.integers(w)) if len(motion) >= 2 * w + length else 0
        count = (len(motion) - offset) // w
        if count * w < length:
            continue
        x = torch.from_numpy(motion[offset:offset + count * w])
        latents = {}
        for name, s in model.streams.items():
            windows = x[:, s].reshape(count, w, -1).to(device)
            z = model.vqvaes[name].latents(windows).reshape(count * w, -1).cpu()
            latents[name] = torch.cat([rest[name], z])  # frames -w..-1 are at rest (used when o = 0)
        first = 0 if offset == 0 else 1
        for k in range(first, count - length // w + 1):
            a = k * w  # the example covers frames a .. a + length of this phase
            columns["audio"].append(torch.from_numpy(mel[offset + a:offset + a + length]))
            columns["motion"].append(x[a:a + length])
            for name in names:
                shift = w if config.model == "window" else 1
                columns[f"{name}_previous"].append(latents[name][w + a - shift:w + a - shift + length])
                columns[f"{name}_target"].append(latents[name][w + a:w + a + length])
    if not columns["audio"]:
        raise TrainerError(f"no clip is long enough for one example of {length} frames")
    arrays = {name: torch.stack(values) for name, values in columns.items()}
    return _batched(arrays, config.transformer_optim.batch_size, rng, length // w, device)


def _transformer_loss(model: Talker, batch: dict, config: TrainConfig) -> tuple[dict[str, torch.Tensor], dict]:
    """Eqs. 14-15: MSE between the decoded prediction and the real motion (group-balanced, as the
    VQ-VAE's reconstruction), and between the predicted and the real latents. The frozen decoder passes the coefficient loss's gradient to
    the predictor."""
    w = config.window
    losses = {}
    for name, s in model.streams.items():
        predicted = model.predictors[name](batch["audio"], batch[f"{name}_previous"])
        b, length, d = predicted.shape
        decoded = model.vqvaes[name].decode(predicted.reshape(b * length // w, w, d)).reshape(b, length, -1)
        losses[f"{name}_coef"] = config.transformer.coefficient_weight * group_balanced(
            (decoded.float() - batch["motion"][..., s]) ** 2, stream_groups(s))
        losses[f"{name}_latent"] = config.transformer.latent_weight * torch.mean(
            (predicted.float() - batch[f"{name}_target"]) ** 2)
    return losses, {}
