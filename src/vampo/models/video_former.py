"""Video Former: a perceiver resampler with temporal attention over first-step VPM features (VPP).

tokens (B, F, N, C_in) → MLP C_in → hidden → D, + time embedding
per layer: learned latents (L per frame) cross-attend to [frame tokens ‖ latents]  (perceiver)
           latents self-attend across frames (temporal)  → FFN
→ (B, F·L, D)       (vpp: (B, 16·14 = 224, 384) from (B, 16, 512, 2560) two-camera tokens)
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from vampo.models.layers import Attention, FeedForward
from vampo.models.presets import VideoFormerConfig, init_weights


class _Layer(nn.Module):
    def __init__(self, cfg: VideoFormerConfig):
        super().__init__()
        d = cfg.dim
        self.norm_x = nn.LayerNorm(d)
        self.norm_lat = nn.LayerNorm(d)
        self.cross = Attention(d, cfg.heads, inner_dim=cfg.latent_dim)
        self.norm_t = nn.LayerNorm(d)
        self.temporal = Attention(d, cfg.heads, inner_dim=cfg.latent_dim)
        self.norm_ff = nn.LayerNorm(d)
        self.ff = FeedForward(d, cfg.ff_mult)

    def forward(self, x: Tensor, lat: Tensor, b: int, f: int) -> Tensor:
        # x (B·F, N, D) frame tokens; lat (B·F, L, D) latents
        ln = self.norm_lat(lat)
        lat = lat + self.cross(ln, torch.cat([self.norm_x(x), ln], dim=1))  # perceiver: kv = [x ‖ latents]
        n_lat, d = lat.shape[1:]
        t = lat.reshape(b, f, n_lat, d).transpose(1, 2).reshape(b * n_lat, f, d)  # (B·L, F, D)
        t = t + self.temporal(self.norm_t(t))
        lat = t.reshape(b, n_lat, f, d).transpose(1, 2).reshape(b * f, n_lat, d)  # (B·F, L, D)
        return lat + self.ff(self.norm_ff(lat))


class VideoFormer(nn.Module):
    """(B, F, N, C_in) feature tokens → (B, F·L, D) condition tokens for the AGM."""

    def __init__(self, cfg: VideoFormerConfig):
        super().__init__()
        self.cfg = cfg
        self.proj_in = nn.Sequential(
            nn.Linear(cfg.input_dim, cfg.mlp_hidden_dim), nn.GELU(), nn.Linear(cfg.mlp_hidden_dim, cfg.dim)
        )
        self.time_emb = nn.Parameter(torch.zeros(cfg.num_frames, 1, cfg.dim))  # (F, 1, D)
        self.latents = nn.Parameter(torch.zeros(cfg.num_latents, cfg.dim))  # (L, D)
        # (N, D): which token of the frame (camera, row, column) a feature came from; None = an unordered set
        self.token_pos_emb = nn.Parameter(torch.zeros(cfg.num_tokens, cfg.dim)) if cfg.num_tokens else None
        self.layers = nn.ModuleList(_Layer(cfg) for _ in range(cfg.depth))
        self.norm_out = nn.LayerNorm(cfg.dim)
        init_weights(self)

    def forward(self, tokens: Tensor) -> Tensor:
        if tokens.ndim != 4 or tokens.shape[-1] != self.cfg.input_dim:
            raise ValueError(f"Video Former input must be (B, F, N, {self.cfg.input_dim}), got {tuple(tokens.shape)}")
        b, f, n, _ = tokens.shape
        if f > self.cfg.num_frames:
            raise ValueError(f"Video Former has a time embedding for {self.cfg.num_frames} frames, got {f}")
        x = self.proj_in(tokens) + self.time_emb[:f]  # (B, F, N, D)
        if self.token_pos_emb is not None:
            if n != self.cfg.num_tokens:
                raise ValueError(f"Video Former has position embeddings for {self.cfg.num_tokens} tokens, got {n}")
            x = x + self.token_pos_emb
        x = x.reshape(b * f, n, self.cfg.dim)  # (B·F, N, D)
        lat = (self.latents[None] + self.time_emb[:f]).repeat(b, 1, 1)  # (B·F, L, D)
        for layer in self.layers:
            lat = layer(x, lat, b, f)
        return self.norm_out(lat).reshape(b, f * self.cfg.num_latents, self.cfg.dim)  # (B, F·L, D)


def build_video_former(cfg: VideoFormerConfig) -> nn.Module:
    """The Video Former of `cfg.arch`: the project's resampler, or VPP's `Video_Former_3D` (vampo.models.vpp)."""
    if cfg.arch == "vpp":
        from vampo.models.vpp.video_former import VPPVideoFormer

        if cfg.num_tokens:
            raise ValueError(f"video_former.num_tokens must be 0 for arch 'vpp' (VPP has no token positions), "
                             f"got {cfg.num_tokens}")  # fmt: skip
        return VPPVideoFormer(cfg)
    if cfg.arch != "vampo":
        raise ValueError(f"video_former.arch must be 'vampo' or 'vpp', got {cfg.arch!r}")
    return VideoFormer(cfg)
