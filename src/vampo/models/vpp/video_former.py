"""VPP's Video Former (`Video_Former_3D` with use_temporal=True), function and parameter names unchanged.

    x (B, T, L, C) → goal_emb MLP C → hidden → D, + time_pos_emb[t] on the features only
    latents (T, n, D), one set per frame (no time embedding on them)
    per layer: latents cross-attend to [norm(features) ‖ norm(latents)] of their frame   (perceiver, 64-d heads)
               latents attend across the T frames, no pre-norm, fused qkv with bias     (D / heads-d heads)
               pre-norm FFN
    → LayerNorm → (B, T·n, D)     (VPP: (B, 16, 512, 2560) → (B, 224, 384))

`state_dict()` keys are VPP's `Video_Former.*` keys without the prefix, one for one (docs/design.md §4).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vampo.models.presets import VideoFormerConfig


class PerceiverAttention(nn.Module):
    """Latents (B', n, D) attend to [norm(x) ‖ norm(latents)]: VPP's PerceiverAttentionLayer."""

    def __init__(self, dim: int, dim_head: int, heads: int):
        super().__init__()
        self.heads = heads
        inner = dim_head * heads
        self.norm_media = nn.LayerNorm(dim)
        self.norm_latents = nn.LayerNorm(dim)
        self.to_q = nn.Linear(dim, inner, bias=False)
        self.to_k = nn.Linear(dim, inner, bias=False)
        self.to_v = nn.Linear(dim, inner, bias=False)
        self.to_out = nn.Linear(inner, dim, bias=False)

    def forward(self, features: Tensor, latents: Tensor) -> Tensor:
        # features (B', L, D), latents (B', n, D); B' = B·T
        b, n, _ = latents.shape
        x = self.norm_media(features)
        lat = self.norm_latents(latents)
        kv = torch.cat([x, lat], dim=1)  # (B', L + n, D): the latents also see themselves
        q, k, v = self.to_q(lat), self.to_k(kv), self.to_v(kv)
        q, k, v = (t.reshape(b, t.shape[1], self.heads, -1).transpose(1, 2) for t in (q, k, v))  # (B', H, ·, d)
        # VPP subtracts the row max before its softmax: the same softmax, which SDPA computes stably anyway.
        out = F.scaled_dot_product_attention(q, k, v)  # scale d^-½ = VPP's dim_head ** -0.5
        return self.to_out(out.transpose(1, 2).reshape(b, n, -1))  # (B', n, D)


class TemporalAttention(nn.Module):
    """Self-attention of a latent across frames (B·n, T, D): VPP's `Attention` (timm style), no pre-norm."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        # VPP's head width here is dim // heads (48 for 384 / 8), not the perceiver's dim_head.
        self.qkv = nn.Linear(dim, 3 * dim, bias=True)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        b, t, d = x.shape
        qkv = self.qkv(x).reshape(b, t, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)  # (3, B·n, H, T, d_h)
        # VPP passes a float mask of ones, i.e. +1 on every logit: a no-op under softmax, so it is left out.
        # Its attention and projection dropouts are 0, and q_norm / k_norm are identities.
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
        return self.proj(out.transpose(1, 2).reshape(b, t, d))  # (B·n, T, D)


def _feed_forward(dim: int, mult: float) -> nn.Sequential:
    """LayerNorm → Linear → GELU → Linear, no biases in the linears (VPP's feed_forward_layer)."""
    inner = int(dim * mult)
    return nn.Sequential(
        nn.LayerNorm(dim), nn.Linear(dim, inner, bias=False), nn.GELU(), nn.Linear(inner, dim, bias=False)
    )


class VPPVideoFormer(nn.Module):
    """Computes VPP's `Video_Former_3D(use_temporal=True)`: (B, T, L, C) features → (B, T·n, D) tokens."""

    def __init__(self, cfg: VideoFormerConfig):
        super().__init__()
        d = cfg.dim
        if cfg.heads < 1 or d % cfg.heads:
            raise ValueError(f"VideoFormerConfig.dim={d} must be divisible by heads={cfg.heads} (temporal attention)")
        if cfg.latent_dim % cfg.heads:
            raise ValueError(f"VideoFormerConfig.latent_dim={cfg.latent_dim} must be divisible by heads={cfg.heads}")
        if cfg.num_tokens:
            raise ValueError(
                f"VPP's Video Former has no token position embedding; num_tokens must be 0, not {cfg.num_tokens}"
            )
        self.cfg = cfg
        # VPP's hidden width is 2·dim; here it is the config's (768 = 2·384 for the vpp preset).
        self.goal_emb = nn.Sequential(
            nn.Linear(cfg.input_dim, cfg.mlp_hidden_dim), nn.GELU(), nn.Linear(cfg.mlp_hidden_dim, d)
        )
        # VPP's num_latents is the total T·n; its latents are per frame, its time embedding one row per frame.
        # Both start as standard normals in VPP (its linears keep PyTorch's default init).
        self.latents = nn.Parameter(torch.randn(cfg.num_frames, cfg.num_latents, d))  # (T, n, D)
        self.time_pos_emb = nn.Parameter(torch.randn(cfg.num_frames, 1, d))  # (T, 1, D)
        self.layers = nn.ModuleList(
            nn.ModuleList(
                [
                    PerceiverAttention(d, cfg.latent_dim // cfg.heads, cfg.heads),
                    TemporalAttention(d, cfg.heads),
                    _feed_forward(d, cfg.ff_mult),
                ]
            )
            for _ in range(cfg.depth)
        )
        self.norm = nn.LayerNorm(d)

    def forward(self, x: Tensor) -> Tensor:
        cfg = self.cfg
        t, n, d = cfg.num_frames, cfg.num_latents, cfg.dim
        # VPP's temporal mask is (num_frame, num_frame) and its output check needs T·n tokens: T is fixed.
        if x.ndim != 4 or x.shape[1] != t or x.shape[3] != cfg.input_dim or x.shape[2] < 1:
            raise ValueError(f"VPP Video Former input must be (B, T={t}, L, C={cfg.input_dim}), got {tuple(x.shape)}")
        b, _, length, _ = x.shape
        # The time embedding goes onto the embedded features only; the latents carry none.
        h = (self.goal_emb(x) + self.time_pos_emb).reshape(b * t, length, d)  # (B·T, L, D)
        lat = self.latents.expand(b, t, n, d).reshape(b * t, n, d)  # (B·T, n, D)
        for perceiver, temporal, ff in self.layers:
            lat = lat + perceiver(h, lat)
            lat = lat.reshape(b, t, n, d).transpose(1, 2).reshape(b * n, t, d)  # (B·n, T, D)
            lat = lat + temporal(lat)
            lat = lat.reshape(b, n, t, d).transpose(1, 2).reshape(b * t, n, d)  # (B·T, n, D)
            lat = lat + ff(lat)
        return self.norm(lat.reshape(b, t * n, d))  # (B, T·n, D), frame-major
