"""`vtfset eval`: the run's predictions on a split against the real coefficients, beside two
baselines that every figure has to beat:

- mean motion: the training set's mean motion at every frame;
- nearest neighbour: each window of w frames takes the motion of the training window whose
  (normalised) log-mel features are closest in L2, a model-free audio-to-motion lookup.

and, as a diagnostic, the real motion passed through the VQ-VAEs (`vqvae_reconstruction`): what
the codebooks keep of it, a bound on what the transformer can reach through the frozen decoders.

    report = evaluate("runs/tiny", "shards/", split="test")
    report["model"]["mouth_l2"], report["mean_motion"]["mouth_l2"]
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch

from vtfset.trainer import checkpoint
from vtfset.trainer.background import beside
from vtfset.trainer.config import TrainConfig
from vtfset.trainer.data import GROUPS, Clip, Normaliser, load_clips
from vtfset.trainer.features import audio_envelope, group_windows, log_mel_frames
from vtfset.trainer.metrics import all_metrics, audio_jaw_correlation, diversity
from vtfset.trainer.model import Talker


def predict_clip(model: Talker, audio: np.ndarray, n_frames: int) -> np.ndarray:
    """Raw motion (n_frames x 184) for 16 kHz mono audio."""
    normaliser = model.normaliser
    mel = normaliser.mel(log_mel_frames(audio, n_frames, model.config.features))
    return normaliser.unmotion(model.predict(mel))


@torch.no_grad()
def reconstruct_clips(model: Talker, motions: list[np.ndarray]) -> list[np.ndarray]:
    """The real motion through the VQ-VAEs (encode, quantize, decode), window by window: what the
    codebook keeps of it, the best the transformer can reach through the frozen decoders. Every
    clip's windows go through as one batch.

    With detail_identity_removed the clip's detail mean is replaced by the training mean first, as
    training saw it: an unseen face's static detail offset is far outside what the encoder was
    trained on and would throw its codes (jaw and expression included) off."""
    normaliser, w = model.normaliser, model.config.window
    prepared = []
    for motion in motions:
        if model.config.detail_identity_removed:
            detail = GROUPS["detail"]
            motion = motion.copy()
            motion[:, detail] += normaliser.motion_mean[detail] - motion[:, detail].mean(0)
        prepared.append(group_windows(normaliser.motion(motion), w))
    windows = torch.from_numpy(np.concatenate(prepared)).to(model.motion_mean.device)
    out = torch.zeros_like(windows)
    for name, s in model.streams.items():
        vq = model.vqvaes[name]
        out[..., s] = vq.decode(vq.latents(windows[..., s]))
    out = out.cpu().numpy()
    results, start = [], 0
    for motion, windowed in zip(motions, prepared):
        mine = out[start:start + len(windowed)]
        start += len(windowed)
        results.append(normaliser.unmotion(mine.reshape(-1, mine.shape[-1])[:len(motion)]))
    return results


class NearestNeighbour:
    """Motion retrieval by audio: training windows indexed by their flattened log-mel features."""

    def __init__(self, clips: list[Clip], normaliser: Normaliser, window: int) -> None:
        keys, values = [], []
        for clip in clips:
            count = clip.frames // window
            if count:
                keys.append(normaliser.mel(clip.mel[:count * window]).reshape(count, -1))
                values.append(clip.motion[:count * window].reshape(count, window, -1))
        self.keys = np.concatenate(keys)  # numpy, not torch: built in a forked process and sent back
        self.values = np.concatenate(values)
        self.window, self.normaliser = window, normaliser

    def predict(self, mel_raw: np.ndarray) -> np.ndarray:
        n = len(mel_raw)
        query = torch.from_numpy(group_windows(self.normaliser.mel(mel_raw), self.window).reshape(-1, self.keys.shape[1]))
        nearest = torch.cdist(query, torch.from_numpy(self.keys)).argmin(1).numpy()
        return self.values[nearest].reshape(-1, self.values.shape[-1])[:n]


EVAL_BATCH = 64  # clips predicted together: one autoregressive pass for all (memory grows with it)


class Scorer:
    """Every metric of a row of motion (one array per clip) against a split's real motion: the
    coefficient metrics and, where the head's regions are known, the vertex metrics."""

    def __init__(self, clips: list[Clip], config: TrainConfig, normaliser: Normaliser,
                 pack: str | Path | None, regions: str | Path | None) -> None:
        self.vertex_metrics, self.vertex_note = _vertex_setup(clips, pack, regions)  # its files checked first
        self.real, self.mels = [c.motion for c in clips], [c.mel for c in clips]
        self.envelopes = [audio_envelope(c.audio, c.frames, config.features) for c in clips]
        self.fps = config.features.fps
        self.scale = normaliser.motion_scale.astype(np.float64)  # the training set's group scales: one yardstick
        self.references = (self.vertex_metrics.references(self.real, self.mels)  # posed once for all rows
                           if self.vertex_metrics is not None else None)

    def __call__(self, motion: list[np.ndarray]) -> dict:
        row = all_metrics(motion, self.real, self.envelopes, self.fps, self.scale)
        if self.vertex_metrics is not None:
            row.update(self.vertex_metrics(motion, self.real, self.mels, self.references))
        return row

    def real_row(self) -> dict:
        row = {"diversity": diversity(self.real, self.scale)}
        row["audio_jaw_r"], row["audio_jaw_lag_s"] = audio_jaw_correlation(self.real, self.envelopes, self.fps)
        if self.vertex_metrics is not None:
            row["ba"] = self.vertex_metrics.real_beat_alignment(self.real, self.mels)
        return row


def nearest_neighbour_index(samples: str | Path | list[dict], config: TrainConfig,
                            run: str | Path) -> NearestNeighbour:
    """The nearest-neighbour baseline's index of the training split, for the model of a run of
    that config (its normalisation statistics are read from the run)."""
    return NearestNeighbour(load_clips(samples, "train", config.features), checkpoint.load_normaliser(Path(run)),
                            config.window)


def evaluate(run: str | Path, samples_or_shards: str | Path | Iterable[dict], split: str = "test",
             baselines: bool = True, device: str | None = None, pack: str | Path | None = None,
             regions: str | Path | None = None) -> dict:
    """Metrics of the run's model (and the baselines) on a split; the training split feeds the
    nearest-neighbour baseline. `device`: cpu, cuda[:N] (default: cuda when present). The vertex
    metrics pose the motion on the stand-in head, or on the head of `pack` (a model pack folder or
    name, the one the shards were made with) with a FLAME head's `regions` (FLAME_masks.pkl)."""
    from vtfset.trainer.training import pick_device

    dev = pick_device(device)
    # A folder that is not a run fails here, before any process starts.
    run_config = checkpoint.read_run_config(Path(run))
    samples = samples_or_shards if isinstance(samples_or_shards, (str, Path)) else list(samples_or_shards)
    # The training split, which only the nearest-neighbour baseline reads, is read in a second
    # process while this one loads the model and scores it (docs/trainer.md, "Speed").
    with (beside(nearest_neighbour_index, samples, run_config, run) if baselines
          else contextlib.nullcontext()) as nearest_neighbour:
        model = checkpoint.load_model(Path(run)).to(dev)
        config = model.config
        normaliser = model.normaliser
        clips = load_clips(samples, split, config.features)
        score = Scorer(clips, config, normaliser, pack, regions)
        report: dict = {"split": split, "clips": len(clips), "frames": int(sum(c.frames for c in clips)),
                        "subjects": sorted({c.subject for c in clips}), "config": config.name,
                        "device": str(dev), "vertex_metrics": score.vertex_note}
        started = time.perf_counter()
        predicted = []
        for a in range(0, len(clips), EVAL_BATCH):
            predicted += [normaliser.unmotion(p) for p in
                          model.predict_many([normaliser.mel(m) for m in score.mels[a:a + EVAL_BATCH]])]
        seconds = time.perf_counter() - started
        windows = sum(-(-c.frames // config.window) for c in clips)
        reconstructed = [r for a in range(0, len(clips), EVAL_BATCH)  # batched, to bound memory
                         for r in reconstruct_clips(model, score.real[a:a + EVAL_BATCH])]
        # The model's and the VQ-VAE diagnostic's rows are scored in another process while this one
        # scores the baselines (docs/trainer.md, "Speed").
        with beside(_score_rows, score, {"model": predicted, "vqvae_reconstruction": reconstructed}) as scored_rows:
            report["model"], report["vqvae_reconstruction"] = {}, {}  # the rows in the report's order
            report["real"] = score.real_row()
            if baselines:
                report["mean_motion"] = score([np.broadcast_to(normaliser.motion_mean, r.shape).copy()
                                               for r in score.real])
                retrieval = nearest_neighbour()  # last of all, to give its process the most time
                report["nearest_neighbour"] = score([retrieval.predict(m) for m in score.mels])
            report.update(scored_rows())
        report["model"]["seconds"] = seconds
        report["model"]["realtime_factor"] = report["frames"] / config.features.fps / max(seconds, 1e-9)
        report["model"]["windows_per_s"] = windows / max(seconds, 1e-9)
    return report


def _score_rows(score: Scorer, rows: dict[str, list[np.ndarray]]) -> dict[str, dict]:
    return {name: score(motion) for name, motion in rows.items()}


def _vertex_setup(clips: list[Clip], pack: str | Path | None, regions: str | Path | None):
    """The vertex metrics for the head the clips' coefficients drive, and the report's note on
    them; (None, why) when that head's lip and upper-face regions are not known."""
    from vtfset.heads import UnsafePickleError
    from vtfset.heads.regions import RegionError
    from vtfset.packs import KINDS, PackError, RegionsUnavailable, load_pack, pack_kind
    from vtfset.trainer.errors import TrainerError
    from vtfset.trainer.vertex_metrics import VertexMetrics

    heads = sorted({c.head for c in clips})
    if len(heads) != 1:
        return None, f"unavailable: the clips drive {', '.join(heads) or 'no head'}; the metrics need one head"
    (kind,) = heads
    if kind not in KINDS:  # samples that name no pack kind vtfset knows (no pack in their json)
        return None, f"unavailable: the clips drive the {kind} head, of no pack kind vtfset knows ({', '.join(KINDS)})"
    loaded = None
    if pack is not None:
        try:
            loaded = load_pack(str(pack), need=("head",))
        except PackError as e:
            raise TrainerError(f"--pack {pack}: {e}") from None
        if loaded.kind != kind:
            raise TrainerError(f"--pack {pack}: a {loaded.kind} pack, but the clips' coefficients drive the {kind} head")
    try:
        head, face_regions, which = pack_kind(kind).regions(loaded, Path(regions) if regions is not None else None)
    except RegionsUnavailable as e:
        return None, f"unavailable: {e}"
    except (RegionError, UnsafePickleError) as e:
        raise TrainerError(f"--regions {e}") from None
    except ValueError as e:  # an option the kind's head cannot take
        raise TrainerError(str(e)) from None
    return VertexMetrics(head, face_regions), f"{which}; millimetres, neutral identity, no head rotation"


def format_report(report: dict) -> str:
    columns = ["pose_l2", "mouth_l2", "jaw_l2", "lips_l2", "detail_l2", "frechet", "diversity", "audio_jaw_r",
               "lve_mm", "fdd_mm", "mod_mm", "ba"]
    lines = [f"eval {report['config']} on {report['split']}: {report['clips']} clips, {report['frames']} frames, "
             f"subjects {', '.join(report['subjects'])}",
             f"{'':<21}" + "".join(f"{c:>12}" for c in columns)]
    for name in ("model", "mean_motion", "nearest_neighbour", "vqvae_reconstruction", "real"):
        if name in report:
            row = report[name]
            lines.append(f"{name:<21}" + "".join(f"{row[c]:>12.4f}" if row.get(c) is not None else f"{'':>12}"
                                                 for c in columns))
    if "vertex_metrics" in report:
        lines.append(f"lve_mm, fdd_mm, mod_mm, ba: {report['vertex_metrics']}")
    if "windows_per_s" in report.get("model", {}):
        lines.append(f"model inference: {report['model']['windows_per_s']:.0f} windows/s on {report.get('device', '?')} "
                     f"({report['model']['realtime_factor']:.0f}x real time), {EVAL_BATCH} clips per batch")
    return "\n".join(lines)
