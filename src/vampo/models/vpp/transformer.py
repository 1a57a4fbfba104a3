"""VPP's action head network: `DiffusionTransformer` as its `GCDenoiser` builds it, function and names unchanged.

    encoder: [lang_emb(goal) ‖ tok_emb(tokens)] (B, 1 + N, D), no positional embedding, 4 pre-norm blocks
             (non-causal, weight-only LayerNorms) → weight-only LayerNorm → context
    σ token: c = MLP(sinusoid(¼ ln σ)) (B, 1, D)
    decoder: action_emb(c_in·a) (B, K, D), 4 blocks of
               x += gate₁ · causal self-attn(shift₁ + LN(x)·scale₁)              (adaLN: shift + x·scale)
               x += cross-attn(LN₃(x), context), causal from the top left: query i sees context[0..i]
               x += gate₂ · MLP(shift₂ + LN(x)·scale₂)
             → weight-only LayerNorm → action_pred → F (B, K, action_dim)

With EDM preconditioning (σ_data 0.5) outside this module, D = c_skip·a + c_out·F is VPP's `GCDenoiser.forward`
(docs/design.md §4, §8). `state_dict()` keys are VPP's `model.inner_model.*` keys without the prefix, minus the
parameters VPP's forward never reads (`UNUSED_VPP_KEYS`).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vampo.models.presets import AGMConfig

# Prefixes (relative to `model.inner_model.`) of VPP parameters its forward never uses: the learned positional
# embedding (never added), the MLP `goal_emb` (the goal goes through `lang_emb`) and the proprioception MLP (no
# `state_obs` in CALVIN's input). A converter drops exactly the keys that start with one of these.
UNUSED_VPP_KEYS: tuple[str, ...] = ("pos_emb", "goal_emb.", "proprio_emb.")


class VPPAttention(nn.Module):
    """VPP's transformer_blocks.Attention: q/k/v linears with bias, output projection without, SDPA + dropouts."""

    def __init__(self, dim: int, heads: int, attn_dropout: float, resid_dropout: float):
        super().__init__()
        self.heads = heads
        self.attn_dropout = attn_dropout
        self.key = nn.Linear(dim, dim)
        self.query = nn.Linear(dim, dim)
        self.value = nn.Linear(dim, dim)
        self.c_proj = nn.Linear(dim, dim, bias=False)
        self.resid_dropout = nn.Dropout(resid_dropout)

    def forward(
        self, x: Tensor, context: Tensor | None = None, mask: Tensor | None = None, causal: bool = False
    ) -> Tensor:
        b, t, d = x.shape
        src = x if context is None else context
        q, k, v = self.query(x), self.key(src), self.value(src)
        q, k, v = (z.reshape(b, z.shape[1], self.heads, d // self.heads).transpose(1, 2) for z in (q, k, v))
        p = self.attn_dropout if self.training else 0.0  # dropout on the attention probabilities, as VPP's SDPA call
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p, is_causal=causal)
        return self.resid_dropout(self.c_proj(y.transpose(1, 2).reshape(b, t, d)))  # (B, T, D)


class VPPMLP(nn.Module):
    """Linear → GELU → Linear, no biases, dropout after (VPP's transformer_blocks.MLP)."""

    def __init__(self, dim: int, mult: int, dropout: float):
        super().__init__()
        self.c_fc = nn.Linear(dim, mult * dim, bias=False)
        self.c_proj = nn.Linear(mult * dim, dim, bias=False)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        return self.dropout(self.c_proj(F.gelu(self.c_fc(x))))


class EncoderBlock(nn.Module):
    """Pre-norm non-causal self-attention + MLP with weight-only LayerNorms (VPP's Block, bias=False)."""

    def __init__(self, cfg: AGMConfig):
        super().__init__()
        d = cfg.dim
        # VPP's own LayerNorm(bias=False): F.layer_norm with a weight and eps 1e-5.
        self.ln_1 = nn.LayerNorm(d, bias=False)
        self.attn = VPPAttention(d, cfg.heads, cfg.attn_dropout, cfg.resid_dropout)
        self.ln_2 = nn.LayerNorm(d, bias=False)
        self.mlp = VPPMLP(d, cfg.ff_mult, cfg.mlp_dropout)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.attn(self.ln_1(x))
        return x + self.mlp(self.ln_2(x))


class AdaLN(nn.Module):
    """SiLU → Linear(D, 6D): six (B, 1, D) modulations (VPP's AdaLNZero; its zero init is commented out)."""

    def __init__(self, dim: int):
        super().__init__()
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))

    def forward(self, c: Tensor) -> tuple[Tensor, ...]:
        return self.modulation(c).chunk(6, dim=-1)


def modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    """shift + x·scale: VPP's `modulate` (not DiT's x·(1 + scale))."""
    return shift + x * scale


def context_mask(num_queries: int, num_keys: int, device: torch.device | None = None) -> Tensor:
    """Boolean (K, M) mask, True where query i may see key j ≤ i: SDPA's top-left is_causal for K ≠ M."""
    # VPP's decoder cross-attention calls SDPA with is_causal=True on (K, M) = (10, 225) scores; PyTorch aligns that
    # mask to the top left on every backend (flash refuses non-square causal). Spelled out so that the function
    # VPP was trained with does not depend on how a PyTorch version reads is_causal for non-square scores.
    return torch.ones(num_queries, num_keys, dtype=torch.bool, device=device).tril()


class DecoderBlock(nn.Module):
    """adaLN-modulated causal self-attention, unmodulated causal cross-attention, modulated MLP (ConditionedBlock)."""

    def __init__(self, cfg: AGMConfig):
        super().__init__()
        d = cfg.dim
        self.ln_1 = nn.LayerNorm(d, bias=False)
        self.attn = VPPAttention(d, cfg.heads, cfg.attn_dropout, cfg.resid_dropout)
        self.cross_att = VPPAttention(d, cfg.heads, cfg.attn_dropout, cfg.resid_dropout)
        self.ln3 = nn.LayerNorm(d)  # torch's LayerNorm, with a bias, in VPP too
        self.ln_2 = nn.LayerNorm(d, bias=False)
        self.mlp = VPPMLP(d, cfg.ff_mult, cfg.mlp_dropout)
        self.adaLN_zero = AdaLN(d)

    def forward(self, x: Tensor, c: Tensor, context: Tensor) -> Tensor:
        # x (B, K, D) actions, c (B, 1, D) σ embedding, context (B, M, D)
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = self.adaLN_zero(c)
        x = x + gate_msa * self.attn(modulate(self.ln_1(x), shift_msa, scale_msa), causal=True)
        x = x + self.cross_att(self.ln3(x), context, mask=context_mask(x.shape[1], context.shape[1], x.device))
        return x + gate_mlp * self.mlp(modulate(self.ln_2(x), shift_mlp, scale_mlp))


class SinusoidalEmbedding(nn.Module):
    """[sin(x·ω_j) ‖ cos(x·ω_j)], ω_j = 10000^(−j/(D/2 − 1)), j < D/2 (VPP's SinusoidalPosEmb); no parameters."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, x: Tensor) -> Tensor:
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=x.device) * (-math.log(10000) / (half - 1)))
        arg = x[..., None] * freqs  # (..., D/2)
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class _Stack(nn.Module):
    """`blocks` then a weight-only LayerNorm `ln` (VPP's TransformerEncoder / TransformerFiLMDecoder)."""

    def __init__(self, blocks: list[nn.Module], dim: int):
        super().__init__()
        self.blocks = nn.Sequential(*blocks)  # iterated, never called: a Sequential only for VPP's `blocks.{i}` names
        self.ln = nn.LayerNorm(dim, bias=False)


class VPPDiffusionTransformer(nn.Module):
    """F(c_in·a, ¼ ln σ, cond) of VPP's `GCDenoiser` inner model; cond {"tokens", "goal"} or {"context"}."""

    def __init__(self, cfg: AGMConfig):
        super().__init__()
        d = cfg.dim
        if cfg.heads < 1 or d % cfg.heads:
            raise ValueError(f"AGMConfig.dim={d} must be divisible by heads={cfg.heads}")
        if d % 2 or d < 4:
            raise ValueError(f"AGMConfig.dim={d} must be even and ≥ 4 (VPP's sinusoidal σ embedding)")
        if cfg.proprio_dim:
            raise ValueError(
                f"VPP's head reads vision and language only; AGMConfig.proprio_dim must be 0, not {cfg.proprio_dim}"
            )
        if cfg.goal_dim == 2 * d:
            # VPP's preprocess_goals keeps the first obs_dim columns of a goal exactly 2·obs_dim wide, which its
            # goal MLP then cannot read; that configuration does not run in VPP.
            raise ValueError(f"AGMConfig.goal_dim={cfg.goal_dim} = 2·dim is not a configuration VPP can run")
        self.cfg = cfg
        # Token width = embedding width (VPP: obs_dim = Video Former width = 384 = embed_dim).
        self.tok_emb = nn.Linear(d, d)
        self.lang_emb = nn.Sequential(nn.Linear(cfg.goal_dim, 2 * d), nn.GELU(), nn.Linear(2 * d, d))
        self.encoder = _Stack([EncoderBlock(cfg) for _ in range(cfg.encoder_layers)], d)
        self.decoder = _Stack([DecoderBlock(cfg) for _ in range(cfg.decoder_layers)], d)
        self.sigma_emb = nn.Sequential(SinusoidalEmbedding(d), nn.Linear(d, 2 * d), nn.Mish(), nn.Linear(2 * d, d))
        self.action_emb = nn.Linear(cfg.action_dim, d)
        self.action_pred = nn.Linear(d, cfg.action_dim)
        self._init_like_vpp()

    def _init_like_vpp(self) -> None:
        # VPP's _init_weights: N(0, 0.02) linear weights, zero biases, unit torch LayerNorms (its own bias-free
        # LayerNorm starts at ones too); the adaLN projections are not zeroed.
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def encode(self, cond: dict[str, Tensor]) -> Tensor:
        """Context (B, 1 + N, D) = encoder([lang_emb(goal) ‖ tok_emb(tokens)]): VPP's forward_enc_only."""
        for key in ("tokens", "goal"):
            if key not in cond:
                raise ValueError(f"VPP AGM cond is missing key {key!r} (has {sorted(cond)})")
        tokens, goal = cond["tokens"], cond["goal"]
        n, d, g = self.cfg.num_obs_tokens, self.cfg.dim, self.cfg.goal_dim
        if tokens.ndim != 3 or tokens.shape[1:] != (n, d):
            raise ValueError(f"VPP AGM cond['tokens'] must be (B, {n}, {d}), got {tuple(tokens.shape)}")
        b = tokens.shape[0]
        if goal.shape == (b, g):
            goal = goal[:, None]  # VPP's preprocess_goals: (B, D_goal) → (B, 1, D_goal)
        if goal.shape != (b, 1, g):
            raise ValueError(
                f"VPP AGM cond['goal'] must be (B, {g}) or (B, 1, {g}) with B={b}, got {tuple(goal.shape)}"
            )
        # Goal token first, then the Video Former tokens; no positional embedding (VPP's pos_emb is never added)
        # and no goal masking (VPP's goal_drop is 0).
        h = torch.cat([self.lang_emb(goal), self.tok_emb(tokens)], dim=1)  # (B, 1 + N, D)
        for blk in self.encoder.blocks:
            h = blk(h)
        return self.encoder.ln(h)

    def forward(self, x_in: Tensor, c_noise: Tensor, cond: dict[str, Tensor]) -> Tensor:
        """F (B, K, action_dim) from x_in = c_in·a (B, K, action_dim) and c_noise = ¼ ln σ (B,): VPP's forward."""
        k, a = self.cfg.chunk, self.cfg.action_dim
        if x_in.ndim != 3 or x_in.shape[1:] != (k, a):
            raise ValueError(f"VPP AGM input must be (B, {k}, {a}), got {tuple(x_in.shape)}")
        if c_noise.shape != (x_in.shape[0],):
            raise ValueError(f"VPP AGM c_noise must be (B,) = ({x_in.shape[0]},), got {tuple(c_noise.shape)}")
        context = cond["context"] if "context" in cond else self.encode(cond)
        # VPP embeds sigma.log() / 4 of the raw σ it receives: our c_noise, the same number.
        c = self.sigma_emb(c_noise.to(x_in.dtype)[:, None])  # (B, 1, D)
        h = self.action_emb(x_in)  # (B, K, D); VPP's embedding dropout is 0 and no positional embedding is added
        for blk in self.decoder.blocks:
            h = blk(h, c, context)
        return self.action_pred(self.decoder.ln(h))
