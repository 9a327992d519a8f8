"""The window transformer (the paper's eqs. 7-11), one per motion stream (pose, mouth).

Motion is cut into windows of w frames. To predict window k+1 of a stream, the transformer reads
    X = [ A_{k+1} ; Z_k ]                       (2w tokens: audio first, then motion)
where A_{k+1} are the next window's audio features (w log-mel vectors, one per frame, projected to
d) and Z_k the current window's quantized latents (w codes, projected to d), each with its own
learned position embedding. Every layer computes, from the same X,
    Q = X W_Q,  K = X W_K,  V = X W_V
    Attention(Q, K, V) = softmax(Q K^T / sqrt(d_k) + M) V
with full (not causal) attention inside the 2w tokens, except for the mask M:
    M_ij = -inf  where i is a motion token (i >= w) and j an audio token (j < w),  0 elsewhere.
That is, the motion tokens of the current window never attend to the next window's audio; the
audio tokens attend to everything (the audio of the whole next window and the current motion).
Our reading of the paper's mask: the current window's motion is already fixed when window k+1 is
predicted, so its representation must not be rewritten by audio it preceded; the audio tokens are
the queries that gather "what the face should do next" from both sides. The prediction of Z_{k+1}
is read at the w audio positions of the last layer (one latent per frame of the next window), and
decoded to motion by the frozen VQ-VAE decoder.

Training uses teacher forcing (Z_k is the VQ-VAE's quantization of the real window k) and the
loss of eqs. 14-15:  L = lambda_c ||D(Z^_{k+1}) - X_{k+1}||^2 + lambda_z ||Z^_{k+1} - Z_{k+1}||^2.
Inference starts from the latents of zero motion (a face at rest) and slides forward a window at
a time, feeding back the quantized prediction.

FrameTransformer is the w/o WinT. ablation: frame-by-frame causal autoregression, token t =
audio_t + latent_{t-1}, causal attention over the last `frame_context` frames, predicting latent_t.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from vtfset.trainer.config import TransformerConfig


class MaskedSelfAttention(nn.Module):
    """Multi-head self-attention with a boolean `allowed` mask (True: query i may attend to key j).

    Written out rather than nn.MultiheadAttention so that the attention weights can be returned
    and checked against the mask.
    """

    def __init__(self, d_model: int, heads: int, dropout: float) -> None:
        super().__init__()
        if d_model % heads:
            raise ValueError(f"d_model {d_model} is not divisible by {heads} heads")
        self.heads, self.head_dim = heads, d_model // heads
        self.qkv = nn.Linear(d_model, 3 * d_model)  # W_Q, W_K, W_V in one product
        self.out = nn.Linear(d_model, d_model)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, allowed: torch.Tensor,
                queries: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """`queries`: only the first that many positions are queries (all of x are keys)."""
        b, n, d = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        if queries is not None:
            q, allowed = q[:, :, :queries], allowed[:queries]
        scores = q @ k.transpose(-1, -2) / math.sqrt(self.head_dim)
        scores = scores.masked_fill(~allowed, float("-inf"))  # + M
        weights = torch.softmax(scores.float(), dim=-1).to(v.dtype)
        context = (self.dropout(weights) @ v).transpose(1, 2).reshape(b, q.shape[2], d)
        return self.out(context), weights


class Block(nn.Module):
    """Pre-norm transformer layer: masked self-attention, then a GELU feed-forward."""

    def __init__(self, config: TransformerConfig) -> None:
        super().__init__()
        d = config.d_model
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.attention = MaskedSelfAttention(d, config.heads, config.dropout)
        self.feed_forward = nn.Sequential(nn.Linear(d, config.ff_mult * d), nn.GELU(),
                                          nn.Linear(config.ff_mult * d, d), nn.Dropout(config.dropout))
        self.dropout = nn.Dropout(config.dropout)

    def forward(self, x: torch.Tensor, allowed: torch.Tensor,
                queries: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """`queries`: compute the output at the first that many positions only."""
        attended, weights = self.attention(self.norm1(x), allowed, queries)
        x = (x if queries is None else x[:, :queries]) + self.dropout(attended)
        return x + self.feed_forward(self.norm2(x)), weights


def window_mask(window: int) -> torch.Tensor:
    """The 2w x 2w `allowed` matrix of the mask M: tokens [audio 0..w-1 | motion w..2w-1];
    motion queries may not attend to audio keys, everything else is allowed."""
    allowed = torch.ones(2 * window, 2 * window, dtype=torch.bool)
    allowed[window:, :window] = False
    return allowed


class WindowTransformer(nn.Module):
    """(A_{k+1}: B x w x n_mels, Z_k: B x w x code_dim) -> Z^_{k+1}: B x w x code_dim."""

    def __init__(self, code_dim: int, n_mels: int, window: int, config: TransformerConfig) -> None:
        super().__init__()
        d = config.d_model
        self.window = window
        self.audio_in = nn.Linear(n_mels, d)
        self.motion_in = nn.Linear(code_dim, d)
        self.audio_position = nn.Parameter(0.02 * torch.randn(1, window, d))
        self.motion_position = nn.Parameter(0.02 * torch.randn(1, window, d))
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.layers))
        self.norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, code_dim)
        self.register_buffer("allowed", window_mask(window), persistent=False)

    def forward(self, audio_next: torch.Tensor, latents_now: torch.Tensor,
                return_attention: bool = False) -> torch.Tensor | tuple[torch.Tensor, list[torch.Tensor]]:
        w = self.window
        if audio_next.shape[1] != w or latents_now.shape[1] != w:
            raise ValueError(f"windows must be {w} frames, got audio {tuple(audio_next.shape)}, "
                             f"latents {tuple(latents_now.shape)}")
        x = torch.cat([self.audio_in(audio_next) + self.audio_position,
                       self.motion_in(latents_now) + self.motion_position], 1)
        attention = []
        # Z^_{k+1} is read at the audio positions only, so in inference the last layer computes
        # no other output (an eighth less work), unless the attention maps are asked for whole.
        # Training keeps the whole layer: the same loss, but gradients that round otherwise would
        # leave the recorded runs (docs/trainer.md) no longer reproducible bit for bit.
        pruned = not self.training and not return_attention
        for i, block in enumerate(self.blocks):
            x, weights = block(x, self.allowed, w if pruned and i == len(self.blocks) - 1 else None)
            attention.append(weights)
        predicted = self.head(self.norm(x[:, :w]))  # read at the next window's (audio) positions
        return (predicted, attention) if return_attention else predicted


class FrameTransformer(nn.Module):
    """The w/o WinT. ablation: (audio_t, latent_{t-1}) for t < L -> latent^_t, causally."""

    def __init__(self, code_dim: int, n_mels: int, context: int, config: TransformerConfig) -> None:
        super().__init__()
        d = config.d_model
        self.context = context
        self.audio_in = nn.Linear(n_mels, d)
        self.motion_in = nn.Linear(code_dim, d)
        self.position = nn.Parameter(0.02 * torch.randn(1, context, d))
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.layers))
        self.norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, code_dim)
        self.register_buffer("allowed", torch.ones(context, context, dtype=torch.bool).tril(), persistent=False)

    def forward(self, audio: torch.Tensor, previous_latents: torch.Tensor) -> torch.Tensor:
        n = audio.shape[1]
        if n > self.context or previous_latents.shape[1] != n:
            raise ValueError(f"at most {self.context} frames of audio and as many previous latents, got "
                             f"{tuple(audio.shape)} and {tuple(previous_latents.shape)}")
        x = self.audio_in(audio) + self.motion_in(previous_latents) + self.position[:, :n]
        for block in self.blocks:
            x, _ = block(x, self.allowed[:n, :n])
        return self.head(self.norm(x))
