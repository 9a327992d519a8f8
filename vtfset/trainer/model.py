"""The whole talker: the normalisation statistics, one VQ-VAE and one predictor per motion
stream, and autoregressive inference from audio.

Streams: `pose` (global rotation, channels 0:3) and `mouth` (jaw, exp, detail: 3:184); with
disentangled = False (the w/o Dis. ablation) a single `motion` stream over all 184 channels.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from vtfset.trainer.config import TrainConfig
from vtfset.trainer.data import ALL_STREAM, MOUTH_STREAM, N_MOTION, POSE_STREAM, Normaliser
from vtfset.trainer.errors import TrainerError
from vtfset.trainer.vqvae import MotionVQVAE
from vtfset.trainer.window import FrameTransformer, WindowTransformer


def streams(config: TrainConfig) -> dict[str, slice]:
    if config.disentangled:
        return {"pose": POSE_STREAM, "mouth": MOUTH_STREAM}
    return {"motion": ALL_STREAM}


class Talker(nn.Module):
    def __init__(self, config: TrainConfig, normaliser: Normaliser | None = None) -> None:
        super().__init__()
        if config.model == "frame" and config.frame_context % config.window:
            raise TrainerError(f"config {config.name!r}: frame_context {config.frame_context} must be a multiple "
                               f"of the window {config.window} (its predictions are decoded window by window)")
        self.config = config
        self.streams = streams(config)
        n_mels = config.features.n_mels
        self.vqvaes = nn.ModuleDict({name: MotionVQVAE(s.stop - s.start, config.window, config.vqvae)
                                     for name, s in self.streams.items()})
        code_dim = config.vqvae.code_dim
        if config.model == "window":
            predictors = {name: WindowTransformer(code_dim, n_mels, config.window, config.transformer)
                          for name in self.streams}
        else:
            predictors = {name: FrameTransformer(code_dim, n_mels, config.frame_context, config.transformer)
                          for name in self.streams}
        self.predictors = nn.ModuleDict(predictors)
        # The statistics are buffers, so they are saved and loaded with the weights.
        self.register_buffer("motion_mean", torch.zeros(N_MOTION))
        self.register_buffer("motion_scale", torch.ones(N_MOTION))
        self.register_buffer("mel_mean", torch.zeros(n_mels))
        self.register_buffer("mel_std", torch.ones(n_mels))
        if normaliser is not None:
            for name, value in normaliser.state_dict().items():
                getattr(self, name).copy_(value)

    @property
    def normaliser(self) -> Normaliser:
        return Normaliser.from_state_dict({name: getattr(self, name).detach().cpu() for name in
                                           ("motion_mean", "motion_scale", "mel_mean", "mel_std")})

    def rest_latents(self, name: str) -> torch.Tensor:
        """w x code_dim: the quantized latents of a window of zero motion (a face at rest), where
        inference starts."""
        s = self.streams[name]
        rest = ((0.0 - self.motion_mean[s]) / self.motion_scale[s]).expand(1, self.config.window, -1)
        return self.vqvaes[name].latents(rest)[0]

    @torch.no_grad()
    def predict(self, mel: np.ndarray) -> np.ndarray:
        """Normalised motion (N x 184) for normalised log-mel features (N x n_mels), autoregressively
        from rest. N need not be a multiple of the window: the last window reads silence past the end."""
        return self.predict_many([mel])[0]

    @torch.no_grad()
    def predict_many(self, mels: list[np.ndarray]) -> list[np.ndarray]:
        """`predict` for several clips at once: their windows go through the networks as one batch,
        so evaluation pays one autoregressive pass for the batch instead of one per clip. The window
        model stops each clip at its own last window; the frame model (causal) runs every clip to
        the longest one's end, the shorter reading silence past theirs, and drops that part. Each
        clip's result is its own pass's: no clip sees another's audio."""
        if not mels:
            return []
        device = self.motion_mean.device
        w = self.config.window
        # Longest first, so that the clips still running at any window are a prefix of the batch
        # and a finished clip costs nothing more.
        order = sorted(range(len(mels)), key=lambda b: -len(mels[b]))
        lengths = [len(mels[b]) for b in order]
        counts = [max(1, math.ceil(n / w)) for n in lengths]
        count = counts[0]
        silence = (math.log(self.config.features.log_floor) - self.mel_mean) / self.mel_std
        audio = silence.expand(len(mels), count * w, -1).clone()  # B x count*w x n_mels
        for row, b in enumerate(order):
            audio[row, :lengths[row]] = torch.as_tensor(mels[b], dtype=torch.float32, device=device)
        out = torch.zeros(len(mels), count * w, N_MOTION, device=device)
        running = torch.tensor(counts, device=device)[:, None] > torch.arange(count, device=device)  # B x count
        for name, s in self.streams.items():
            vq, predictor = self.vqvaes[name], self.predictors[name]
            rest = self.rest_latents(name)  # w x code_dim
            if self.config.model == "window":
                windows = torch.zeros(len(mels), count, w, rest.shape[1], device=device)
                latents = rest.expand(len(mels), -1, -1)
                for k in range(count):
                    active = int(running[:, k].sum())
                    latents = vq.quantizer.quantize(predictor(audio[:active, k * w:(k + 1) * w], latents[:active]))
                    windows[:active, k] = latents
                # The decoder reads each window on its own: all windows decode as one batch at the end.
                decoded = torch.zeros(len(mels), count, w, s.stop - s.start, device=device)
                decoded[running] = vq.decode(windows[running])
                out[:, :, s] = decoded.reshape(len(mels), count * w, -1)
            else:
                latents = torch.empty(len(mels), count * w, rest.shape[1], device=device)
                context = predictor.context
                start = rest[-1:].expand(len(mels), 1, -1)
                for t in range(count * w):
                    a = max(0, t + 1 - context)
                    previous = torch.cat([start, latents[:, :t]], dim=1)[:, a:t + 1]
                    predicted = predictor(audio[:, a:t + 1], previous)[:, -1]
                    latents[:, t] = vq.quantizer.quantize(predicted)
                out[:, :, s] = vq.decode(latents.reshape(len(mels) * count, w, -1)).reshape(len(mels), count * w, -1)
        results = [None] * len(mels)
        for row, b in enumerate(order):
            results[b] = out[row, :lengths[row]].cpu().numpy()
        return results
