"""Transformer building blocks shared by the Video Former and the AGM (pre-norm, PyTorch SDPA)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class Attention(nn.Module):
    """Multi-head attention of queries x (B, N, D) over context (B, M, D_ctx); inner width = heads × head dim."""

    def __init__(
        self, dim: int, heads: int, inner_dim: int | None = None, context_dim: int | None = None, dropout: float = 0.0
    ):
        super().__init__()
        inner_dim = inner_dim or dim
        if inner_dim % heads:
            raise ValueError(f"attention inner width {inner_dim} is not divisible by {heads} heads")
        self.heads = heads
        self.dropout = dropout
        self.to_q = nn.Linear(dim, inner_dim, bias=False)
        self.to_kv = nn.Linear(context_dim or dim, 2 * inner_dim, bias=False)
        self.to_out = nn.Linear(inner_dim, dim)

    def forward(self, x: Tensor, context: Tensor | None = None) -> Tensor:
        context = x if context is None else context
        b, n, _ = x.shape
        q = self.to_q(x)
        k, v = self.to_kv(context).chunk(2, dim=-1)
        # (B, N, H·d) → (B, H, N, d)
        q, k, v = (t.reshape(b, t.shape[1], self.heads, -1).transpose(1, 2) for t in (q, k, v))
        out = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return self.to_out(out.transpose(1, 2).reshape(b, n, -1))  # (B, N, D)


class FeedForward(nn.Sequential):
    """Linear → GELU → Linear with expansion `mult`."""

    def __init__(self, dim: int, mult: int = 4, dropout: float = 0.0):
        super().__init__(nn.Linear(dim, dim * mult), nn.GELU(), nn.Dropout(dropout), nn.Linear(dim * mult, dim))


class Block(nn.Module):
    """Pre-norm self-attention (+ optional cross-attention to a context) + FFN, residual."""

    def __init__(self, dim: int, heads: int, cross: bool = False, ff_mult: int = 4, dropout: float = 0.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, dropout=dropout)
        self.cross = cross
        if cross:
            self.norm_x = nn.LayerNorm(dim)
            self.norm_ctx = nn.LayerNorm(dim)
            self.cross_attn = Attention(dim, heads, dropout=dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.ff = FeedForward(dim, ff_mult, dropout)

    def forward(self, x: Tensor, context: Tensor | None = None) -> Tensor:
        x = x + self.attn(self.norm1(x))
        if self.cross:
            x = x + self.cross_attn(self.norm_x(x), self.norm_ctx(context))
        return x + self.ff(self.norm2(x))


def fourier_embedding(c_noise: Tensor, dim: int, max_period: float = 100.0) -> Tensor:
    """(B,) c_noise = ¼ ln σ → (B, dim) sin/cos features at log-spaced frequencies 1 … max_period."""
    half = dim // 2
    freqs = torch.exp(torch.linspace(0, math.log(max_period), half, device=c_noise.device))
    arg = c_noise.float()[:, None] * freqs[None]  # (B, dim/2)
    return torch.cat([arg.sin(), arg.cos()], dim=-1)
