"""The motion VQ-VAEs: a transformer encoder maps a window of w frames of (normalised) motion to
w latents, each snapped to the nearest of K codebook entries, and a transformer decoder maps the
w quantized latents back to motion. One VQ-VAE for head pose (3 channels), one for the mouth (jaw
3 + exp 50 + detail 128 = 181); the w/o Dis. ablation uses one over all 184.

Loss (the paper's eqs. 12-13), with sg the stop-gradient:
    L_rec = |X - D(z_q)|_1     (in training, averaged per channel group: data.group_balanced)
    L_vq  = ||sg[z_e] - z_q||^2 + beta ||z_e - sg[z_q]||^2
The decoder sees z_e + sg[z_q - z_e] (straight-through): in the forward pass the quantized
latents, in the backward pass the reconstruction's gradient passes to the encoder unchanged.
With `ema`, the codebook follows exponential moving averages of the encoder outputs assigned to
each code instead of the codebook term.

Latents are per frame (no temporal downsampling): the window transformer then predicts one latent
per frame of the next window.
"""

from __future__ import annotations

import torch
from torch import nn

from vtfset.trainer.config import VQConfig


def transformer_stack(d_model: int, layers: int, heads: int, ff_mult: int, dropout: float) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(d_model, heads, d_model * ff_mult, dropout, activation="gelu",
                                       batch_first=True, norm_first=True)
    # enable_nested_tensor only matters for padding masks, which windows never have.
    return nn.TransformerEncoder(layer, layers, norm=nn.LayerNorm(d_model), enable_nested_tensor=False)


class Quantizer(nn.Module):
    """Nearest-neighbour codebook of K x D, with usage counting for codes-used / perplexity."""

    def __init__(self, config: VQConfig) -> None:
        super().__init__()
        self.config = config
        self.codebook = nn.Parameter(torch.randn(config.codebook_size, config.code_dim) / config.code_dim**0.5,
                                     requires_grad=not config.ema)
        self.register_buffer("initialised", torch.tensor(False))
        self.register_buffer("ema_size", torch.ones(config.codebook_size))
        self.register_buffer("ema_sum", self.codebook.detach().clone())
        self.register_buffer("usage", torch.zeros(config.codebook_size))  # counts since reset_usage

    def indices(self, z_e: torch.Tensor) -> torch.Tensor:
        flat = z_e.reshape(-1, z_e.shape[-1]).float()
        distance = (flat.pow(2).sum(1, keepdim=True) - 2 * flat @ self.codebook.float().T
                    + self.codebook.float().pow(2).sum(1)[None])
        return distance.argmin(1).reshape(z_e.shape[:-1])

    def lookup(self, indices: torch.Tensor) -> torch.Tensor:
        return self.codebook[indices]

    def quantize(self, z_e: torch.Tensor) -> torch.Tensor:
        """The nearest codes (no gradient path; for inference and teacher forcing)."""
        return self.lookup(self.indices(z_e)).to(z_e.dtype)

    def forward(self, z_e: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(straight-through z_q, the VQ loss term, indices)."""
        if self.training and not bool(self.initialised):
            self._initialise(z_e.detach())
        idx = self.indices(z_e)
        z_q = self.lookup(idx).to(z_e.dtype)
        if self.training:
            self.usage += torch.bincount(idx.reshape(-1), minlength=self.config.codebook_size).to(self.usage)
            if self.config.ema:
                self._ema_update(z_e.detach(), idx)
        commitment = torch.mean((z_e - z_q.detach()) ** 2)
        if self.config.ema:
            loss = self.config.beta * commitment
        else:
            loss = torch.mean((z_e.detach() - z_q) ** 2) + self.config.beta * commitment
        return z_e + (z_q - z_e).detach(), loss, idx

    @torch.no_grad()
    def _initialise(self, z_e: torch.Tensor) -> None:
        """Codes start at randomly chosen encoder outputs, so none starts far from the data."""
        flat = z_e.reshape(-1, z_e.shape[-1]).float()
        pick = torch.randint(len(flat), (self.config.codebook_size,), device=flat.device)
        self.codebook.data.copy_(flat[pick] + 1e-3 * torch.randn_like(flat[pick]))
        self.ema_sum.copy_(self.codebook.data)
        self.ema_size.fill_(1.0)
        self.initialised.fill_(True)

    @torch.no_grad()
    def _ema_update(self, z_e: torch.Tensor, idx: torch.Tensor) -> None:
        decay = self.config.ema_decay
        flat = z_e.reshape(-1, z_e.shape[-1]).float()
        onehot = torch.nn.functional.one_hot(idx.reshape(-1), self.config.codebook_size).float()
        self.ema_size.mul_(decay).add_(onehot.sum(0), alpha=1 - decay)
        self.ema_sum.mul_(decay).add_(onehot.T @ flat, alpha=1 - decay)
        n = self.ema_size.sum()
        size = (self.ema_size + 1e-5) / (n + self.config.codebook_size * 1e-5) * n  # Laplace smoothing
        self.codebook.data.copy_(self.ema_sum / size[:, None])

    @torch.no_grad()
    def reset_dead_codes(self, z_e: torch.Tensor) -> int:
        """Move the codes unused since reset_usage onto random encoder outputs; returns how many."""
        dead = (self.usage == 0).nonzero().reshape(-1)
        if len(dead) == 0:
            return 0
        flat = z_e.reshape(-1, z_e.shape[-1]).float()
        pick = torch.randint(len(flat), (len(dead),), device=flat.device)
        self.codebook.data[dead] = flat[pick] + 1e-3 * torch.randn_like(flat[pick])
        self.ema_sum[dead] = self.codebook.data[dead]
        self.ema_size[dead] = 1.0
        return len(dead)

    def usage_stats(self) -> tuple[int, float]:
        """(codes used, perplexity exp(H)) over the assignments counted since reset_usage."""
        total = self.usage.sum()
        if total == 0:
            return 0, 0.0
        p = self.usage / total
        entropy = -(p[p > 0] * p[p > 0].log()).sum()
        return int((self.usage > 0).sum()), float(entropy.exp())

    def reset_usage(self) -> None:
        self.usage.zero_()


class MotionVQVAE(nn.Module):
    """Windows B x w x C of normalised motion -> B x w x code_dim latents -> B x w x C."""

    def __init__(self, channels: int, window: int, config: VQConfig) -> None:
        super().__init__()
        self.channels, self.window, self.config = channels, window, config
        d = config.d_model
        self.encoder_in = nn.Linear(channels, d)
        self.encoder_position = nn.Parameter(torch.zeros(1, window, d))
        self.encoder = transformer_stack(d, config.layers, config.heads, config.ff_mult, config.dropout)
        self.encoder_out = nn.Linear(d, config.code_dim)
        self.quantizer = Quantizer(config)
        self.decoder_in = nn.Linear(config.code_dim, d)
        self.decoder_position = nn.Parameter(torch.zeros(1, window, d))
        self.decoder = transformer_stack(d, config.layers, config.heads, config.ff_mult, config.dropout)
        self.decoder_out = nn.Linear(d, channels)
        nn.init.normal_(self.encoder_position, std=0.02)
        nn.init.normal_(self.decoder_position, std=0.02)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """z_e: B x w x code_dim."""
        h = self.encoder_in(x) + self.encoder_position[:, : x.shape[1]]
        return self.encoder_out(self.encoder(h))

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        h = self.decoder_in(z) + self.decoder_position[:, : z.shape[1]]
        return self.decoder_out(self.decoder(h))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(reconstruction, L_rec, L_vq, indices)."""
        z_e = self.encode(x)
        z_q, vq_loss, idx = self.quantizer(z_e)
        reconstruction = self.decode(z_q)
        return reconstruction, torch.mean(torch.abs(reconstruction - x)), vq_loss, idx  # training.py balances groups

    @torch.no_grad()
    def latents(self, x: torch.Tensor) -> torch.Tensor:
        """The quantized latents of windows (teacher forcing's inputs and targets)."""
        return self.quantizer.quantize(self.encode(x))
