"""The action generation model: an MDT-style diffusion transformer over action chunks, EDM σ_data = 0.5.

    encoder: [goal ‖ (proprio) ‖ Video Former tokens] (B, 1 (+1) + F·L, D) → context  (vpp: 225 × 384, 4 layers)
    decoder: [σ token ‖ c_in·a_σ tokens] (B, 1 + K, D), self-attn + cross-attn to context → F_θ (B, K, 7)
    D_θ(a; σ) = c_skip·a + c_out·F_θ   (EDM Table 1, σ_data 0.5)

Sampling: the probability-flow ODE with Euler steps on a Karras (or VPP's exponential) schedule (DDIM ≡ Euler
in EDM form), 10 deterministic steps from a_T = σ_max·ε; the final step lands on D(·; σ_min), clipped to [−1, 1].
`arch: vpp` swaps the raw network for VPP's `DiffusionTransformer` (vampo.models.vpp), with the same wrapper, and
returns the chunk unclipped as VPP does.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from vampo.diffusion import (
    EDMDenoiser,
    Preconditioning,
    denoising_loss,
    euler_sample,
    exponential_sigmas,
    karras_sigmas,
    sample_log_logistic_sigmas,
    sample_training_sigmas,
)
from vampo.diffusion.noise import Generators, randn
from vampo.models.layers import Block, fourier_embedding
from vampo.models.presets import AGMConfig, init_weights

AGM_COND_KEYS = ("tokens", "goal")  # + "proprio" (B, proprio_dim) raw robot_obs when cfg.proprio_dim > 0


class ActionTransformer(nn.Module):
    """F_θ(c_in·a, c_noise, cond) with cond = {"tokens": (B, N, D), "goal": (B, D_goal)[, "proprio": (B, P)]}."""

    def __init__(self, cfg: AGMConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.dim
        self.goal_proj = nn.Linear(cfg.goal_dim, d)
        n_ctx = 1 + (cfg.proprio_dim > 0) + cfg.num_obs_tokens
        if cfg.proprio_dim > 0:
            self.proprio_proj = nn.Linear(cfg.proprio_dim, d)
            # Standardisation of robot_obs; set from the training data (`set_proprio_stats`), saved with the weights.
            self.register_buffer("proprio_mean", torch.zeros(cfg.proprio_dim))
            self.register_buffer("proprio_std", torch.ones(cfg.proprio_dim))
        self.obs_pos_emb = nn.Parameter(torch.zeros(1, n_ctx, d))  # (1, 1 [+ 1] + N, D)
        self.encoder = nn.ModuleList(
            Block(d, cfg.heads, ff_mult=cfg.ff_mult, dropout=cfg.dropout) for _ in range(cfg.encoder_layers)
        )
        self.enc_norm = nn.LayerNorm(d)
        self.sigma_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.action_in = nn.Linear(cfg.action_dim, d)
        self.action_pos_emb = nn.Parameter(torch.zeros(1, 1 + cfg.chunk, d))  # (1, 1 + K, D)
        self.decoder = nn.ModuleList(
            Block(d, cfg.heads, cross=True, ff_mult=cfg.ff_mult, dropout=cfg.dropout) for _ in range(cfg.decoder_layers)
        )
        self.dec_norm = nn.LayerNorm(d)
        self.action_out = nn.Linear(d, cfg.action_dim)
        self.action_out.zero_init = True  # F_θ = 0 at init: D starts as c_skip·a, a stable EDM start
        init_weights(self)

    def encode(self, cond: dict[str, Tensor]) -> Tensor:
        """Context (B, 1 + N, D) from the goal and the observation tokens (independent of σ; reusable)."""
        for k in AGM_COND_KEYS:
            if k not in cond:
                raise ValueError(f"AGM cond is missing key {k!r} (has {sorted(cond)})")
        tokens, goal = cond["tokens"], cond["goal"]
        n, d = self.cfg.num_obs_tokens, self.cfg.dim
        if tokens.ndim != 3 or tokens.shape[1:] != (n, d):
            raise ValueError(f"AGM cond['tokens'] must be (B, {n}, {d}), got {tuple(tokens.shape)}")
        if goal.shape != (tokens.shape[0], self.cfg.goal_dim):
            raise ValueError(f"AGM cond['goal'] must be (B, {self.cfg.goal_dim}), got {tuple(goal.shape)}")
        ctx = [self.goal_proj(goal)[:, None]]  # (B, 1, D)
        if self.cfg.proprio_dim > 0:
            ctx.append(self.proprio_proj(self._proprio(cond, tokens.shape[0]))[:, None])  # (B, 1, D)
        h = torch.cat([*ctx, tokens], dim=1) + self.obs_pos_emb  # (B, 1 [+ 1] + N, D)
        for blk in self.encoder:
            h = blk(h)
        return self.enc_norm(h)

    def _proprio(self, cond: dict[str, Tensor], b: int) -> Tensor:
        p = self.cfg.proprio_dim
        if "proprio" not in cond:
            raise ValueError(f"AGM cond is missing key 'proprio' (robot_obs (B, {p})): this head has proprio_dim={p}")
        x = cond["proprio"]
        if x.shape != (b, p):
            raise ValueError(f"AGM cond['proprio'] must be (B, {p}) = ({b}, {p}), got {tuple(x.shape)}")
        return (x.to(self.proprio_mean.dtype) - self.proprio_mean) / self.proprio_std

    def forward(self, x_in: Tensor, c_noise: Tensor, cond: dict[str, Tensor]) -> Tensor:
        context = cond["context"] if "context" in cond else self.encode(cond)
        s = self.sigma_mlp(fourier_embedding(c_noise, self.cfg.dim))[:, None]  # (B, 1, D)
        h = torch.cat([s, self.action_in(x_in)], dim=1) + self.action_pos_emb  # (B, 1 + K, D)
        for blk in self.decoder:
            h = blk(h, context)
        return self.action_out(self.dec_norm(h[:, 1:]))  # (B, K, action_dim)


def build_action_net(cfg: AGMConfig) -> nn.Module:
    """The raw network F_θ of `cfg.arch`: the project's `ActionTransformer` or VPP's `DiffusionTransformer`."""
    if cfg.arch == "vpp":
        from vampo.models.vpp.transformer import VPPDiffusionTransformer

        if cfg.proprio_dim:
            raise ValueError(f"agm.proprio_dim must be 0 for arch 'vpp' (VPP's head reads no proprioception), "
                             f"got {cfg.proprio_dim}")  # fmt: skip
        return VPPDiffusionTransformer(cfg)
    if cfg.arch != "vampo":
        raise ValueError(f"agm.arch must be 'vampo' or 'vpp', got {cfg.arch!r}")
    if cfg.attn_dropout or cfg.resid_dropout or cfg.mlp_dropout:
        raise ValueError("agm.attn_dropout / resid_dropout / mlp_dropout are VPP's (arch 'vpp'); arch 'vampo' uses "
                         "agm.dropout")  # fmt: skip
    return ActionTransformer(cfg)


class ActionGenerationModel(EDMDenoiser):
    """`agm(a, sigma, cond) -> denoised` actions (B, K, action_dim), an EDM denoiser with σ_data 0.5."""

    def __init__(self, cfg: AGMConfig):
        super().__init__(
            build_action_net(cfg), Preconditioning("edm", sigma_data=cfg.sigma_data, p_mean=cfg.p_mean, p_std=cfg.p_std)
        )
        self.cfg = cfg

    def denoise(self, tokens: Tensor, actions: Tensor, goal: Tensor, sigma: Tensor | float) -> Tensor:
        """D(a; σ, c) for Video Former tokens (B, N, D) and goal (B, D_goal) or (B, 1, D_goal): VPP's
        `GCDenoiser.forward({"state_images": tokens, "modality": "lang"}, actions, goal, sigma)` for arch 'vpp'."""
        if goal.ndim == 3 and goal.shape[1] == 1:
            goal = goal[:, 0]
        return self(actions, sigma, {"tokens": tokens, "goal": goal})

    @torch.no_grad()
    def set_proprio_stats(self, robot_obs: Tensor, min_std: float = 1e-2) -> None:
        """Standardise proprioception by the mean/std of training `robot_obs` (N, P); constant dims get `min_std`."""
        if self.cfg.proprio_dim <= 0:
            return
        x = robot_obs.double().reshape(-1, self.cfg.proprio_dim)
        self.net.proprio_mean.copy_(x.mean(0))
        self.net.proprio_std.copy_(x.std(0, unbiased=False).clamp_min(min_std))

    def sigmas(self, device: torch.device | str | None = None) -> Tensor:
        """`cfg.schedule` of `num_steps` σ in [σ_min, σ_max] then 0 (11 entries for the paper's 10 steps)."""
        c = self.cfg
        if c.schedule == "exponential":
            return exponential_sigmas(c.num_steps, c.sigma_min, c.sigma_max, device=device)
        if c.schedule != "karras":
            raise ValueError(f"agm.schedule must be 'karras' or 'exponential', got {c.schedule!r}")
        return karras_sigmas(c.num_steps, c.sigma_min, c.sigma_max, device=device)

    def training_sigmas(self, n: int, generator: torch.Generator | None, device: torch.device | str) -> Tensor:
        """(n,) training σ: ln σ ~ N(p_mean, p_std²) (EDM: −1.2, 1.2) or VPP's log-logistic(ln σ_data, 0.5) on
        [σ_min, σ_max]."""
        c = self.cfg
        if c.sigma_density == "loglogistic":
            return sample_log_logistic_sigmas(
                n, math.log(c.sigma_data), 0.5, c.sigma_min, c.sigma_max, generator=generator, device=device
            )
        if c.sigma_density != "lognormal":
            raise ValueError(f"agm.sigma_density must be 'lognormal' or 'loglogistic', got {c.sigma_density!r}")
        return sample_training_sigmas(n, self.pre, generator, device=device)

    def loss(self, actions: Tensor, cond: dict[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        """L_action = E λ(σ)·||D(a + σε, σ, c) − a||² (EDM weighting = VPP's MSE on the F target), σ per
        `cfg.sigma_density`."""
        sigma = self.training_sigmas(actions.shape[0], generator, actions.device)
        return denoising_loss(self, actions, cond, self.pre, generator, sigma=sigma)

    def sample(
        self, cond: dict[str, Tensor], generator: Generators = None, differentiable: bool = False
    ) -> Tensor:
        """(B, K, action_dim) actions by `num_steps` deterministic Euler (DDIM) steps, clipped to [−1, 1] except for
        `arch: vpp` (VPP's sampler returns them unclipped, and CALVIN's robot scales them unclipped).

        `differentiable=True` keeps the graph (for ∂a/∂v in the effective-rank analysis); else no grad.
        """
        with torch.set_grad_enabled(differentiable and torch.is_grad_enabled()):
            return self._sample(cond, generator)

    def _sample(self, cond: dict[str, Tensor], generator: Generators) -> Tensor:
        b = cond["tokens"].shape[0]
        device = cond["tokens"].device
        sigmas = self.sigmas(device)
        a = sigmas[0] * randn((b, self.cfg.chunk, self.cfg.action_dim), generator, device=device)
        ctx = {"context": self.net.encode(cond)}  # the encoder runs once, not once per step
        out = euler_sample(self, a, sigmas, ctx)
        return out if self.cfg.arch == "vpp" else out.clamp(-1, 1)
