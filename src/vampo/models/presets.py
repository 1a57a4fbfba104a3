"""Named size presets of every model (tiny for 2 CPU cores; svd / vpp for GPUs) and all weight init.

The dataclasses here are the single source of truth for architecture hyper-parameters; checkpoints store
them (diffusers `config.json` for the UNet and VAE, `vampo_*.json` for the rest) and loaders compare them.
Shapes are those of docs/design.md §3–§4 for the `svd`/`vpp` presets.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

import torch
from torch import nn

# ----------------------------------------------------------------------------------------------- VAE


@dataclass(frozen=True)
class VAEConfig:
    """A diffusers VAE: SVD's `AutoencoderKLTemporalDecoder` ("temporal") or a plain `AutoencoderKL` ("kl")."""

    # "temporal" is SVD's (3-D conv decoder, decodes a clip); "kl" is cheaper and what the tiny preset trains.
    kind: Literal["temporal", "kl"] = "kl"
    # Channel width per resolution level; len − 1 downsamplings (3 levels: 64 px → 16 latent px).
    block_out_channels: tuple[int, ...] = (32, 64, 64)
    # ResNet layers per level; SVD uses 2.
    layers_per_block: int = 1
    # Latent channels C of (F, C, h, w); 4 in SVD.
    latent_channels: int = 4
    # GroupNorm groups ("kl" only; the temporal decoder fixes 32); must divide every block width.
    norm_num_groups: int = 16
    # diffusers' `sample_size`, recorded in the VAE's config.json only: frames are resized to the VPM's
    # `cond.image_size`, never to this (SVD's release says 768; VPP encodes 256² frames).
    sample_size: int = 64
    # Latents are stored × this (SD/SVD 0.18215); the tiny VAE sets it to 1/std of its latents after training.
    scaling_factor: float = 1.0

    @property
    def downsample(self) -> int:
        """Pixel → latent side ratio."""
        return 2 ** (len(self.block_out_channels) - 1)


# ---------------------------------------------------------------------------------------------- UNet


@dataclass(frozen=True)
class UNetConfig:
    """Arguments of diffusers `UNetSpatioTemporalConditionModel` (field names are diffusers' own)."""

    # diffusers' `sample_size`, recorded in the UNet's config.json only (SVD's release: 96). vampo never reads
    # it: the latent side is `cond.image_size` / the VAE's downsampling (32 for VPP's 256² frames).
    sample_size: int = 16
    # Noisy latent ‖ first-frame latent (SVD image-to-video conditioning) = 2 × latent channels.
    in_channels: int = 8
    # The v-prediction has the latent's channels.
    out_channels: int = 4
    # Down path; the last level has no attention (SVD: 3 cross-attention levels + 1 plain).
    down_block_types: tuple[str, ...] = (
        "CrossAttnDownBlockSpatioTemporal",
        "CrossAttnDownBlockSpatioTemporal",
        "DownBlockSpatioTemporal",
    )
    # Up path mirrors it; up_blocks[0] (plain) and up_blocks[1] are where VPP's features come from.
    up_block_types: tuple[str, ...] = (
        "UpBlockSpatioTemporal",
        "CrossAttnUpBlockSpatioTemporal",
        "CrossAttnUpBlockSpatioTemporal",
    )
    # Widths per level (multiples of 32: the spatio-temporal blocks use 32 GroupNorm groups).
    block_out_channels: tuple[int, ...] = (32, 32, 64)
    # Sinusoidal width of each of the 3 added time ids (fps, motion bucket, noise augmentation).
    addition_time_embed_dim: int = 32
    # = 3 × addition_time_embed_dim (the three ids are embedded and concatenated).
    projection_class_embeddings_input_dim: int = 96
    # ResNets per level (up blocks get one more).
    layers_per_block: int = 1
    # Key/value width of text cross-attention = text token width × text_repeat.
    cross_attention_dim: int = 384
    # Transformer blocks per attention level.
    transformer_layers_per_block: int = 1
    # Heads per level (head width = channels / heads).
    num_attention_heads: tuple[int, ...] = (1, 1, 2)
    # diffusers' `num_frames`, recorded only (SVD: 14, SVD-XT: 25); the clip length is `cond.num_frames`.
    num_frames: int = 8

    def diffusers_kwargs(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


# ------------------------------------------------------------------------------------ VPM conditioning


@dataclass(frozen=True)
class ConditioningConfig:
    """How the VPM is conditioned and sampled: ONE setting shared by SFT, GRPO rollout and feature extraction."""

    # "minilm": the dataset's 384-d sentence embedding `lang_emb`; "clip": a CLIP text model from a local path.
    text_encoder: Literal["minilm", "clip"] = "minilm"
    # Width of one text token as the encoder returns it (MiniLM 384, CLIP ViT-B/32 512).
    text_dim: int = 384
    # Text tokens per prompt (MiniLM: 1 sentence token; CLIP: VPP's 20-token max length).
    text_tokens: int = 1
    # Tokens are concatenated this many times along width before cross-attention (VPP: CLIP 512 → 1024).
    text_repeat: int = 1
    # Frame side in pixels the VAE encodes, for every camera (VPP: 256, its `diffusion_extract.py` derives it as
    # 96 · 8 // 3); the latent side is this / the VAE's downsampling. Not the VAE's or UNet's `sample_size`.
    image_size: int = 64
    # Frames F of every generated clip: SFT targets, GRPO rollouts and first-step features (VPP: 16).
    num_frames: int = 8
    # SVD micro-conditioning ids, fixed (the reference code used different values in SFT/rollout/features).
    # fps_id is the value fed as the first id: SVD's pipeline feeds fps − 1, i.e. 6 for 7 fps clips; VPP's
    # feature extractor feeds [4, 127, 0], which is what its action head was trained on.
    fps_id: int = 6
    motion_bucket_id: int = 127
    noise_aug_strength: float = 0.02
    # The conditioning frame enters the UNet unscaled (SVD's pipeline uses the VAE mode without the scaling
    # factor); the latent cache stores scaled latents, so the UNet input is first_latent × this (= 1/s).
    first_latent_scale: float = 1.0
    # Sampling / feature-extraction schedule (docs/design.md §4): Karras, 20 steps, σ ∈ [0.002, 700].
    num_steps: int = 20
    sigma_min: float = 0.002
    sigma_max: float = 700.0
    # Denoise the clip relative to its conditioning frame, D(x) = z_0 + D'(x − z_0): a tabletop clip is mostly
    # its first frame, which a tiny CPU model would otherwise spend its whole budget learning to copy.
    # SVD/VPP checkpoints predict absolute latents (False).
    residual: bool = False
    # EDM data std the scalings assume (SVD: 1 for absolute latents; ~0.1 for tabletop residual clips).
    sigma_data: float = 1.0
    # SFT noise distribution ln σ ~ N(p_mean, p_std²) (SVD fine-tuning: 0.7, 1.6); centred on σ_data's scale.
    p_mean: float = 0.7
    p_std: float = 1.6
    # Up-blocks whose outputs form the first-step feature (VPP: 0 and 1), resized to the largest and concatenated.
    feature_blocks: tuple[int, ...] = (0, 1)
    # Interpolation used to bring up_blocks[0]'s map to the feature resolution (VPP: ×2 nearest, F.interpolate's
    # default; the tiny preset was trained with bilinear).
    feature_resize: Literal["bilinear", "nearest"] = "bilinear"


@dataclass(frozen=True)
class VPMConfig:
    """The video prediction model: SVD UNet + VAE + conditioning."""

    unet: UNetConfig = field(default_factory=UNetConfig)
    vae: VAEConfig = field(default_factory=VAEConfig)
    cond: ConditioningConfig = field(default_factory=ConditioningConfig)

    @property
    def feature_dim(self) -> int:
        """Channels of the first-step feature: sum of the chosen up-blocks' output widths."""
        rev = tuple(reversed(self.unet.block_out_channels))
        return sum(rev[i] for i in self.cond.feature_blocks)

    @property
    def latent_size(self) -> int:
        """Latent side h = w: `cond.image_size` over the VAE's downsampling (VPP: 256 / 8 = 32)."""
        return self.cond.image_size // self.vae.downsample

    @property
    def feature_size(self) -> int:
        """Side of the feature map: the resolution of the deepest-numbered chosen up-block's output."""
        levels = len(self.unet.block_out_channels)
        i = max(self.cond.feature_blocks)
        # up_blocks[i] ends with an upsampler unless it is the last block.
        down = 2 ** (levels - 1 - i - (1 if i < levels - 1 else 0))
        return self.latent_size // down


# -------------------------------------------------------------------------------------- Video Former


@dataclass(frozen=True)
class VideoFormerConfig:
    """Perceiver resampler with temporal attention: (B, F, N, C_in) features → (B, F·L, D) tokens."""

    # "vampo": the project's resampler (pre-norm temporal attention, optional token positions); "vpp": the
    # function and parameter names of VPP's `Video_Former_3D`, so that VPP's trained weights load unchanged.
    arch: Literal["vampo", "vpp"] = "vampo"
    # Channels of a feature token (VPP's code: 2560 = two up-blocks; the paper's table lists 1280).
    input_dim: int = 96
    # Hidden width of the input MLP (VPP: 2560 → 768 → 384).
    mlp_hidden_dim: int = 128
    # Token width D (paper: 384).
    dim: int = 64
    # Learned latents per frame L (paper: 14).
    num_latents: int = 4
    # Frames F the time embedding covers (paper: 16).
    num_frames: int = 8
    # Attention heads (paper: 8).
    heads: int = 4
    # Inner attention width = heads × head width (paper's "latent dim" 512 = 8 × 64).
    latent_dim: int = 64
    # Layers of (perceiver cross-attention, temporal self-attention, FFN) (paper: 6).
    depth: int = 2
    # FFN expansion.
    ff_mult: int = 4
    # Feature tokens N per frame that get a learned position embedding; 0 = none, as in VPP's Video Former,
    # whose cross-attention then sees a frame's tokens as an unordered set: where things are must be read
    # from the features themselves.
    num_tokens: int = 0


# ------------------------------------------------------------------------------------------------ AGM


@dataclass(frozen=True)
class AGMConfig:
    """MDT-style diffusion-transformer action head with EDM preconditioning (σ_data 0.5)."""

    # "vampo": the project's head (pre-norm blocks, Fourier σ token); "vpp": the function and parameter names of
    # VPP's `DiffusionTransformer` inside its `GCDenoiser` (adaLN decoder, causal cross-attention), so that VPP's
    # trained weights load unchanged.
    arch: Literal["vampo", "vpp"] = "vampo"
    # Width of every token (paper: 384).
    dim: int = 64
    # Attention heads (paper: 8).
    heads: int = 4
    # Encoder layers over [goal ‖ Video Former tokens] (paper: 4).
    encoder_layers: int = 2
    # Decoder layers over the noisy action chunk with cross-attention (paper: 4).
    decoder_layers: int = 2
    # Condition tokens from the Video Former (F·L); the goal token makes the paper's 225 = 224 + 1.
    num_obs_tokens: int = 32
    # Width of the goal (instruction) vector (MiniLM 384; CLIP projection 512).
    goal_dim: int = 384
    # Proprioception (`robot_obs`, 15) as one more encoder token, standardised by statistics stored with the
    # weights; 0 = none (VPP: vision and language only). The tiny head needs it: on the built-in benchmark's
    # held-out windows it cuts the action MSE of a 1500-step head from 0.31 to 0.18 (benchmarks/agm_proprio.py).
    proprio_dim: int = 0
    # Action chunk K × action_dim (paper: 10 × 7).
    chunk: int = 10
    action_dim: int = 7
    # FFN expansion.
    ff_mult: int = 4
    # Deterministic sampling steps (paper: 10) over σ ∈ [σ_min, σ_max] (VPP: 0.001, 80).
    num_steps: int = 10
    sigma_min: float = 0.001
    sigma_max: float = 80.0
    # Sampling schedule: "karras" (EDM, ρ = 7) or "exponential" (log-linear in σ; VPP's).
    schedule: Literal["karras", "exponential"] = "karras"
    # Training σ: "lognormal" ln σ ~ N(−1.2, 1.2²) (EDM) or "loglogistic" with loc ln σ_data, scale 0.5,
    # truncated to [σ_min, σ_max] (VPP's).
    sigma_density: Literal["lognormal", "loglogistic"] = "lognormal"
    # Mean / std of ln σ for "lognormal" (EDM Table 1: −1.2 / 1.2). EDM's draws σ > 1 16 % of the time and σ > 20,
    # where the 10-step sampler's first steps run, 0.02 % (experiments/agm_error.py scores D there).
    p_mean: float = -1.2
    p_std: float = 1.2
    # EDM data std of the actions (in [-1, 1]).
    sigma_data: float = 0.5
    # Dropout inside attention/FFN ("vampo" arch).
    dropout: float = 0.0
    # VPP's three dropout rates ("vpp" arch only; VPP trains with 0.3 / 0.1 / 0.05): on the attention
    # probabilities, on each residual branch, and inside the MLP.
    attn_dropout: float = 0.0
    resid_dropout: float = 0.0
    mlp_dropout: float = 0.0


@dataclass(frozen=True)
class PolicyConfig:
    """Video Former + AGM on top of a VPM's first-step features (both cameras)."""

    video_former: VideoFormerConfig = field(default_factory=VideoFormerConfig)
    agm: AGMConfig = field(default_factory=AGMConfig)
    # Camera views passed through the VPM (batched) and concatenated along tokens (VPP: static + gripper).
    cameras: tuple[str, ...] = ("rgb_static", "rgb_gripper")
    # Where the AGM's goal vector comes from: "text" = the VPM's text encoder (MiniLM `lang_emb`, or the CLIP text
    # model's projected embedding); "openai_clip" = OpenAI CLIP's `encode_text` from `goal_encoder/` (VPP's
    # `language_goal`, ViT-B/32 text tower, fp16-rounded weights, context 77).
    goal: Literal["text", "openai_clip"] = "text"
    # Gripper action dimension is snapped to ±1 when executing (CALVIN's binary gripper).
    binarize_gripper: bool = True
    # Average-pool each camera's first-step feature map over feature_pool × feature_pool cells before it becomes
    # tokens (1 = VPP's full map). The Video Former's cost grows with the token count: `tiny_pooled` pools
    # 16 × 16 → 4 × 4 so its AGM can see ~10⁶ training samples on 2 cores (1.5 ms per sample instead of 18).
    feature_pool: int = 1


# --------------------------------------------------------------------------------------------- presets

# Residual clips of the built-in benchmark have std ≈ 0.096 (measured on the 48-episode training cache).
TINY_VPM = VPMConfig(cond=ConditioningConfig(residual=True, sigma_data=0.1, p_mean=-1.6, p_std=1.6))

SVD_VPM = VPMConfig(
    unet=UNetConfig(
        sample_size=96,
        in_channels=8,
        out_channels=4,
        down_block_types=(
            "CrossAttnDownBlockSpatioTemporal",
            "CrossAttnDownBlockSpatioTemporal",
            "CrossAttnDownBlockSpatioTemporal",
            "DownBlockSpatioTemporal",
        ),
        up_block_types=(
            "UpBlockSpatioTemporal",
            "CrossAttnUpBlockSpatioTemporal",
            "CrossAttnUpBlockSpatioTemporal",
            "CrossAttnUpBlockSpatioTemporal",
        ),
        block_out_channels=(320, 640, 1280, 1280),
        addition_time_embed_dim=256,
        projection_class_embeddings_input_dim=768,
        layers_per_block=2,
        cross_attention_dim=1024,
        transformer_layers_per_block=1,
        num_attention_heads=(5, 10, 20, 20),
        num_frames=25,
    ),
    vae=VAEConfig(
        kind="temporal",
        block_out_channels=(128, 256, 512, 512),
        layers_per_block=2,
        latent_channels=4,
        norm_num_groups=32,
        sample_size=768,
        scaling_factor=0.18215,
    ),
    cond=ConditioningConfig(
        text_encoder="clip",
        text_dim=512,
        text_tokens=20,
        text_repeat=2,
        image_size=256,
        num_frames=16,
        fps_id=4,
        motion_bucket_id=127,
        noise_aug_strength=0.0,
        first_latent_scale=1 / 0.18215,
        feature_resize="nearest",
    ),
)

TINY_POLICY = PolicyConfig(
    video_former=VideoFormerConfig(input_dim=TINY_VPM.feature_dim, num_frames=TINY_VPM.cond.num_frames),
    agm=AGMConfig(num_obs_tokens=TINY_VPM.cond.num_frames * VideoFormerConfig().num_latents, proprio_dim=15),
)

# TINY_POLICY reading 4 × 4-pooled maps: two cameras × 16 = 32 feature tokens per frame, placed by a learned
# position embedding (a pooled cell no longer carries its position in its neighbourhood). 12× cheaper per
# training sample, so the ~10⁶ samples the head needs train in 26 min on 2 cores (docs/results.md).
TINY_POOLED_POLICY = dataclasses.replace(
    TINY_POLICY,
    video_former=dataclasses.replace(TINY_POLICY.video_former, num_tokens=2 * (TINY_VPM.feature_size // 4) ** 2),
    feature_pool=4,
)

# VPP's heads, function and parameter names (its policy_conf/VPP_Calvinabc_train.yaml): the preset a converted VPP
# checkpoint loads into (`vampo convert vpp`), and what `train-agm --preset vpp` trains from scratch.
VPP_POLICY = PolicyConfig(
    video_former=VideoFormerConfig(
        arch="vpp",
        input_dim=SVD_VPM.feature_dim,  # 2560 (VPP's code); the paper's table lists one up-block's 1280
        mlp_hidden_dim=768,
        dim=384,
        num_latents=14,
        num_frames=16,
        heads=8,
        latent_dim=512,
        depth=6,
    ),
    agm=AGMConfig(
        arch="vpp",
        dim=384,
        heads=8,
        encoder_layers=4,
        decoder_layers=4,
        num_obs_tokens=16 * 14,
        goal_dim=512,
        chunk=10,
        action_dim=7,
        num_steps=10,
        sigma_min=0.001,
        sigma_max=80.0,
        schedule="exponential",
        sigma_density="loglogistic",
        attn_dropout=0.3,
        resid_dropout=0.1,
        mlp_dropout=0.05,
    ),
    goal="openai_clip",
)

VPM_PRESETS: dict[str, VPMConfig] = {"tiny": TINY_VPM, "svd": SVD_VPM}
# TINY_POLICY reading 2 × 2-pooled maps (8 feature tokens per frame), 4× cheaper per sample than tiny_pooled. An
# MLP on frozen first-step features predicts held-out chunks better from 2 × 2 cells than from 4 × 4
# (experiments/feature_probe.py), yet an AGM on them acts worse on the demo suite: 6 % of first subtasks after
# 2000 steps on 26 k windows, against 19 % for tiny_pooled after 4000 on 13 k (docs/results.md, "The demo
# suite"). Kept as that measured ablation, not a recommendation.
TINY_COARSE_POLICY = dataclasses.replace(
    TINY_POLICY,
    video_former=dataclasses.replace(TINY_POLICY.video_former, num_tokens=2 * (TINY_VPM.feature_size // 8) ** 2),
    feature_pool=8,
)

POLICY_PRESETS: dict[str, PolicyConfig] = {
    "tiny": TINY_POLICY, "tiny_pooled": TINY_POOLED_POLICY, "tiny_coarse": TINY_COARSE_POLICY, "vpp": VPP_POLICY,
}  # fmt: skip


def vpm_preset(name: str) -> VPMConfig:
    """The VPM preset called `name` (tiny, svd)."""
    if name not in VPM_PRESETS:
        raise ValueError(f"unknown VPM preset {name!r}; known: {sorted(VPM_PRESETS)}")
    return VPM_PRESETS[name]


def policy_preset(name: str) -> PolicyConfig:
    """The Video Former + AGM preset called `name` (`POLICY_PRESETS`)."""
    if name not in POLICY_PRESETS:
        raise ValueError(f"unknown policy preset {name!r}; known: {sorted(POLICY_PRESETS)}")
    return POLICY_PRESETS[name]


# ------------------------------------------------------------------------------- (de)serialisation


# Keys a stored config may lack because checkpoints written before the key existed do not have it; they then
# mean the behaviour of that time (the field's default). Only keys where a wrong fill-in cannot go unnoticed
# qualify: `num_tokens`, `proprio_dim`, `arch` and `goal` change the module's weights (a position embedding, a
# proprioception projection, VPP's layout, a goal encoder), so a checkpoint that needed another value fails the
# state-dict check; the schedule, density and VPP-dropout keys arrived with the "vpp" arch, and the lognormal
# density's p_mean / p_std later, so a checkpoint without them was written when their defaults were the only
# behaviour. Every other key is required.
LEGACY_OPTIONAL: dict[type, frozenset[str]] = {  # `vampo.config.from_dict(..., complete=True, optional=this)`
    VideoFormerConfig: frozenset({"num_tokens", "arch"}),
    PolicyConfig: frozenset({"goal"}),
    AGMConfig: frozenset(
        {"proprio_dim", "arch", "schedule", "sigma_density", "attn_dropout", "resid_dropout", "mlp_dropout",
         "p_mean", "p_std"}
    ),
}


def config_from_json(cls: type, data: Any, source: str, prefix: str = "") -> Any:
    """A model config from a checkpoint's stored JSON: complete and typed (`vampo.config.from_dict`)."""
    from vampo.config import from_dict

    return from_dict(cls, data, source, complete=True, optional=LEGACY_OPTIONAL, prefix=prefix)


# ------------------------------------------------------------------------------------------ weight init


def init_weights(module: nn.Module) -> None:
    """The project's init for its own transformers (Video Former, AGM): trunc-normal(0.02) linears, unit norms.

    The diffusers UNet and VAE keep diffusers' own initialisation (what a from-scratch SVD would use);
    zero-initialised output projections are set by the modules that own them (`zero_init`).
    """
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            if m.weight is not None:
                nn.init.ones_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, std=0.02)
    for name, p in module.named_parameters():
        if name.endswith("latents") or name.endswith("pos_emb") or name.endswith("time_emb"):
            with torch.no_grad():
                nn.init.normal_(p, std=0.02)
    for m in module.modules():
        if getattr(m, "zero_init", False) and isinstance(m, nn.Linear):
            nn.init.zeros_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
