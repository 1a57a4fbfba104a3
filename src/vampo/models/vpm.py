"""The video prediction model: SVD's `UNetSpatioTemporalConditionModel` in EDM v-prediction form (docs/design.md §4).

    D_θ(x; σ, c) = c_skip·x + c_out·F_θ([c_in·x ‖ z_0], c_noise, text, ids)
    c_skip = 1/(σ²+1), c_out = −σ/√(σ²+1), c_in = 1/√(σ²+1), c_noise = ¼ ln σ      (σ_data = 1)

x (B, F, C, h, w) are scaled VAE latents; z_0 is the first-frame latent repeated over F (8 UNet input channels
for 4-channel latents). `VideoPredictionModel(x, sigma, cond)` is the denoiser of docs/interfaces.md, with
cond = {"first_latent": (B, C, h, w) scaled, "text": (B, L, D_text)}; the checkpoint is a diffusers-layout
folder: `unet/`, `vae/` and `vampo_vpm.json` (conditioning), which is what VPP/VAMPO checkpoints look like.
"""

from __future__ import annotations

import inspect
import logging
from pathlib import Path
from typing import Any

import torch
from diffusers import UNetSpatioTemporalConditionModel
from torch import Tensor, nn

from vampo.config import config_diff, config_to_dict
from vampo.diffusion import EDMDenoiser, HybridSample, Preconditioning, hybrid_sample, karras_sigmas
from vampo.diffusion.noise import Generators, randn
from vampo.models.checkpoint import (
    CONFIG,
    DIFFUSERS_WEIGHTS,
    META_FORMAT,
    load_checked,
    read_json,
    read_meta_json,
    read_state_dict,
    write_json,
)
from vampo.models.presets import (
    SVD_VPM,
    ConditioningConfig,
    UNetConfig,
    VPMConfig,
    config_from_json,
)
from vampo.models.text import CLIPText, TextEncoder, build_text_encoder
from vampo.models.vae import VAE, build_vae, load_vae, vae_config_from_json, vae_config_of

log = logging.getLogger(__name__)

VAMPO_VPM_JSON = "vampo_vpm.json"
COND_KEYS = ("first_latent", "text")
# diffusers config fields vampo records but never reads (image size and clip length live in `cond`).
RECORDED_ONLY = frozenset({"unet.sample_size", "unet.num_frames"})


def check_image_size(cfg: VPMConfig) -> None:
    """Raise naming `cond.image_size` unless it gives a latent side the VAE and the UNet's levels divide."""
    side, d = cfg.cond.image_size, cfg.vae.downsample
    unet_div = 2 ** (len(cfg.unet.block_out_channels) - 1)
    if side < 1 or side % d or (side // d) % unet_div:
        raise ValueError(
            f"cond.image_size {side} must be a multiple of the VAE's downsampling {d} × the UNet's {unet_div} "
            f"(latent side {side / d:g}); VPP uses 256"
        )
    if cfg.cond.num_frames < 1:
        raise ValueError(f"cond.num_frames must be >= 1, got {cfg.cond.num_frames}")


def build_unet(cfg: UNetConfig) -> UNetSpatioTemporalConditionModel:
    """A freshly initialised SVD UNet of the given preset (diffusers' own init)."""
    return UNetSpatioTemporalConditionModel(**cfg.diffusers_kwargs())


def unet_config_of(unet: UNetSpatioTemporalConditionModel) -> UNetConfig:
    """The preset dataclass describing an instantiated UNet."""
    c = unet.config
    kw = {}
    for name, default in config_to_dict(UNetConfig()).items():
        v = c.get(name, default)
        kw[name] = tuple(v) if isinstance(v, list | tuple) else v
    return UNetConfig(**kw)


class SVDConditionedUNet(nn.Module):
    """F_θ(x_in, c_noise, cond): SVD's image-to-video conditioning around the diffusers UNet.

    The ONLY place the micro-conditioning ids are built, so SFT, rollout and feature extraction agree.
    """

    def __init__(self, unet: UNetSpatioTemporalConditionModel, cond_cfg: ConditioningConfig):
        super().__init__()
        self.unet = unet
        self.cond_cfg = cond_cfg
        width = cond_cfg.text_dim * cond_cfg.text_repeat
        if width != unet.config.cross_attention_dim:
            raise ValueError(
                f"text_dim × text_repeat = {cond_cfg.text_dim} × {cond_cfg.text_repeat} = {width} must equal the "
                f"UNet's cross_attention_dim {unet.config.cross_attention_dim}"
            )

    def added_time_ids(self, batch: int, device: torch.device, dtype: torch.dtype) -> Tensor:
        """(B, 3) = [fps_id, motion_bucket_id, noise_aug_strength], identical for every call."""
        c = self.cond_cfg
        ids = torch.tensor([c.fps_id, c.motion_bucket_id, c.noise_aug_strength], device=device, dtype=dtype)
        return ids.expand(batch, 3)

    def forward(self, x_in: Tensor, c_noise: Tensor, cond: dict[str, Tensor]) -> Tensor:
        check_cond(cond, x_in)
        b, f, c, h, w = x_in.shape
        z0 = (cond["first_latent"] * self.cond_cfg.first_latent_scale).to(x_in.dtype)  # (B, C, h, w)
        z0 = z0[:, None].expand(b, f, c, h, w)  # (B, F, C, h, w)
        sample = torch.cat([x_in, z0], dim=2)  # (B, F, 2C, h, w)
        text = cond["text"].to(x_in.dtype)  # (B, L, D_text)
        if self.cond_cfg.text_repeat > 1:
            text = torch.cat([text] * self.cond_cfg.text_repeat, dim=-1)  # (B, L, D_text·r), VPP's duplication
        ids = self.added_time_ids(b, x_in.device, x_in.dtype)
        return self.unet(sample, c_noise, encoder_hidden_states=text, added_time_ids=ids, return_dict=False)[0]


def meta_unet(path: Path) -> UNetSpatioTemporalConditionModel:
    """The UNet of VPM folder `path` built on the meta device from `unet/config.json` (shapes only), checked."""
    if not (path / "unet").is_dir():
        raise FileNotFoundError(f"{path}: no unet/ folder (a VPM checkpoint holds unet/, vae/, {VAMPO_VPM_JSON})")
    raw = read_json(path / "unet" / CONFIG)
    if raw.get("_class_name") not in (None, "UNetSpatioTemporalConditionModel"):
        raise ValueError(f"{path / 'unet' / CONFIG}: _class_name {raw['_class_name']!r} is not an SVD UNet")
    try:
        with torch.device("meta"):
            return UNetSpatioTemporalConditionModel.from_config(raw)
    except (TypeError, ValueError, KeyError, IndexError) as e:  # diffusers checks little; its errors name no file
        problem = f"{type(e).__name__}: {e}"
        raise ValueError(f"{path / 'unet' / CONFIG}: cannot build the UNet from it ({problem})") from e


def stored_conditioning(
    path: Path, vae_sample_size: int | None = None, unet_num_frames: int | None = None
) -> ConditioningConfig:
    """The conditioning a VPM folder was saved with (`vampo_vpm.json`), or VPP's for a plain SVD/VPP folder.

    A `vampo_vpm.json` written before image size and clip length were conditioning keys gets the values that set
    them then — the VAE's `sample_size` and the UNet's `num_frames` (read from their config.json unless given).
    """
    meta_path = path / VAMPO_VPM_JSON
    if not meta_path.is_file():
        log.info("%s has no %s; using VPP's conditioning", path, VAMPO_VPM_JSON)
        return SVD_VPM.cond
    stored = dict(read_meta_json(meta_path, "cond"))
    if "image_size" not in stored:
        if vae_sample_size is None:
            size = read_json(path / "vae" / CONFIG).get("sample_size")
            vae_sample_size = size if isinstance(size, int) else int(size[0])
        stored["image_size"] = vae_sample_size
    if "num_frames" not in stored:
        if unet_num_frames is None:
            default = inspect.signature(UNetSpatioTemporalConditionModel.__init__).parameters["num_frames"].default
            unet_num_frames = read_json(path / "unet" / CONFIG).get("num_frames", default)
        stored["num_frames"] = unet_num_frames
    return config_from_json(ConditioningConfig, stored, str(meta_path), "cond.")


def check_cond(cond: Any, x: Tensor) -> None:
    """Validate the VPM condition dict against x (B, F, C, h, w); errors name the key."""
    if x.ndim != 5:
        raise ValueError(f"VPM input must be (B, F, C, h, w), got shape {tuple(x.shape)}")
    if not isinstance(cond, dict):
        raise ValueError(f"VPM cond must be a dict with keys {COND_KEYS}, got {type(cond).__name__}")
    for k in COND_KEYS:
        if k not in cond:
            raise ValueError(f"VPM cond is missing key {k!r} (has {sorted(cond)})")
    b, _, c, h, w = x.shape
    if tuple(cond["first_latent"].shape) != (b, c, h, w):
        raise ValueError(f"cond['first_latent'] must be {(b, c, h, w)}, got {tuple(cond['first_latent'].shape)}")
    if cond["text"].ndim != 3 or cond["text"].shape[0] != b:
        raise ValueError(f"cond['text'] must be (B={b}, L, D_text), got {tuple(cond['text'].shape)}")


class VideoPredictionModel(EDMDenoiser):
    """SVD VPM as a v-prediction `EDMDenoiser`: `vpm(x, sigma, cond) -> denoised`, x (B, F, C, h, w).

    `vae` and a CLIP `text_encoder` (frozen, optional) travel with the checkpoint, as in a diffusers pipeline
    folder; only `unet` parameters are trained.
    """

    def __init__(
        self,
        unet: UNetSpatioTemporalConditionModel,
        cfg: VPMConfig,
        vae: VAE | None = None,
        text_encoder: CLIPText | None = None,
    ):
        c = cfg.cond
        super().__init__(SVDConditionedUNet(unet, c), Preconditioning("v", c.sigma_data, c.p_mean, c.p_std))
        if unet_config_of(unet) != cfg.unet:
            raise ValueError(f"UNet does not match cfg.unet ({'; '.join(config_diff(cfg.unet, unet_config_of(unet)))})")
        check_image_size(cfg)
        self.cfg = cfg
        self.vae = vae.eval().requires_grad_(False) if vae is not None else None
        if text_encoder is not None and (c.text_encoder != "clip" or text_encoder.dim != c.text_dim):
            raise ValueError(f"a CLIP text encoder of width {text_encoder.dim} does not fit cond.text_encoder "
                             f"{c.text_encoder!r} with text_dim {c.text_dim}")  # fmt: skip
        self.text_encoder = text_encoder.requires_grad_(False) if text_encoder is not None else None

    def text_encoder_or(self, clip_path: str | Path | None = None) -> TextEncoder:
        """The text encoder of this VPM's conditioning: its own CLIP folder's, else one built (from `clip_path`)."""
        c = self.cfg.cond
        if clip_path is None and self.text_encoder is not None:
            return self.text_encoder
        return build_text_encoder(c.text_encoder, c.text_dim, c.text_tokens, clip_path)

    def forward(self, x: Tensor, sigma: Tensor | float, cond: Any = None) -> Tensor:
        """D(x; σ, c); with `cond.residual`, z_0 + D'(x − z_0) — the same EDM denoiser on the shifted clip."""
        if not self.cfg.cond.residual:
            return super().forward(x, sigma, cond)
        check_cond(cond, x)
        z0 = cond["first_latent"][:, None].to(x.dtype)  # (B, 1, C, h, w), broadcast over frames
        return z0 + super().forward(x - z0, sigma, cond)

    @property
    def unet(self) -> UNetSpatioTemporalConditionModel:
        return self.net.unet

    @classmethod
    def from_config(cls, cfg: VPMConfig, with_vae: bool = True) -> VideoPredictionModel:
        """A freshly initialised VPM (and VAE) of the given preset."""
        return cls(build_unet(cfg.unet), cfg, build_vae(cfg.vae) if with_vae else None)

    # ------------------------------------------------------------------------------------ sampling

    def sigmas(self, device: torch.device | str | None = None) -> Tensor:
        """The sampling / feature-extraction schedule: Karras, `num_steps` steps in [σ_min, σ_max], then 0."""
        c = self.cfg.cond
        return karras_sigmas(c.num_steps, c.sigma_min, c.sigma_max, device=device)

    def latent_shape(self, num_frames: int | None = None) -> tuple[int, int, int, int]:
        """(F, C, h, w) of one generated clip: `cond.num_frames` frames at `cond.image_size` / VAE downsampling."""
        side = self.cfg.latent_size
        return (num_frames or self.cfg.cond.num_frames, self.cfg.unet.out_channels, side, side)

    def initial_noise(
        self, batch: int, generator: Generators = None, num_frames: int | None = None
    ) -> Tensor:
        """x_T = σ_0·ε, shape (B, F, C, h, w): the sampler's start (the first σ of `sigmas()`); ε from one generator
        or one per clip."""
        device = next(self.unet.parameters()).device
        eps = randn((batch, *self.latent_shape(num_frames)), generator, device=device)
        return self.sigmas(device)[0] * eps

    def sample(
        self,
        cond: dict[str, Tensor],
        generator: torch.Generator | None = None,
        stochastic_steps: int = 0,
        x: Tensor | None = None,
        num_frames: int | None = None,
    ) -> HybridSample:
        """Generate clips with the Euler Hybrid sampler (k = 0: the ODE sampler) from x_T (drawn if not given)."""
        b = cond["first_latent"].shape[0]
        if x is None:
            x = self.initial_noise(b, generator, num_frames)
        return hybrid_sample(
            self, x, self.sigmas(x.device), cond, stochastic_steps=stochastic_steps, generator=generator
        )

    @staticmethod
    def make_cond(first_latent: Tensor, text: Tensor) -> dict[str, Tensor]:
        """The cond dict of docs/interfaces.md from (B, C, h, w) scaled latents and (B, L, D_text) tokens."""
        return {"first_latent": first_latent, "text": text}

    # ---------------------------------------------------------------------------------- checkpoints

    def save_pretrained(self, path: str | Path) -> None:
        """Write `path/unet/`, `path/vae/` (diffusers layout, safetensors) and `path/vampo_vpm.json`."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        self.unet.save_pretrained(str(path / "unet"), safe_serialization=True)
        if self.vae is not None:
            self.vae.save_pretrained(str(path / "vae"), safe_serialization=True)
        if self.text_encoder is not None:
            self.text_encoder.save_pretrained(path)  # text_encoder/ + tokenizer/
        write_json(path / VAMPO_VPM_JSON, {"format": META_FORMAT, "cond": config_to_dict(self.cfg.cond)})

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        expected: VPMConfig | None = None,
        with_vae: bool = True,
        variant: str | None = None,
        cond: ConditioningConfig | None = None,
    ) -> VideoPredictionModel:
        """Load a diffusers-layout VPM folder (`unet/`, `vae/`, optional `text_encoder/` + `tokenizer/` and
        `vampo_vpm.json`), fully checked.

        A plain VPP/SVD folder has no `vampo_vpm.json`; it then gets VPP's conditioning (CLIP, 20 tokens, 256²
        frames, 16 frames, ids [4, 127, 0]). `expected` compares UNet, VAE and conditioning configs field by
        field (not the UNet's and VAE's recorded `sample_size`/`num_frames`, which vampo never reads); `variant`
        reads e.g. `diffusion_pytorch_model.fp16.safetensors` (weights are cast to float32); `cond` replaces the
        stored conditioning (the converter sets the widths of the CLIP model it pairs with a plain VPP folder).
        """
        path = Path(path)
        if not path.is_dir():
            raise FileNotFoundError(f"VPM checkpoint folder not found: {path}")
        unet = meta_unet(path)  # the checkpoint's tensors become its weights below (one host copy)
        vae = load_vae(path / "vae", expected.vae if expected is not None else None) if with_vae else None
        if vae is not None:
            vae_cfg = vae_config_of(vae)
        elif (path / "vae" / CONFIG).is_file():  # described but not loaded (GRPO with a latent reward)
            vae_cfg = vae_config_from_json(read_json(path / "vae" / CONFIG), str(path / "vae" / CONFIG))
        else:
            vae_cfg = expected.vae if expected is not None else SVD_VPM.vae
        if cond is None:
            cond = stored_conditioning(path, vae_cfg.sample_size, unet.config.num_frames)
        cfg = VPMConfig(unet=unet_config_of(unet), vae=vae_cfg, cond=cond)
        if expected is not None:
            diff = config_diff(expected.unet, cfg.unet, "unet.") + config_diff(expected.cond, cfg.cond, "cond.")
            diff = [d for d in diff if d.split(":")[0] not in RECORDED_ONLY]
            if diff:
                raise ValueError(f"{path}: VPM config mismatch ({'; '.join(diff)})")
        text_encoder = None
        if cond.text_encoder == "clip" and (path / "text_encoder").is_dir():
            text_encoder = CLIPText.from_pretrained(path, max_length=cond.text_tokens)
        weights = (
            DIFFUSERS_WEIGHTS
            if variant is None
            else DIFFUSERS_WEIGHTS.replace(".safetensors", f".{variant}.safetensors")
        )
        state = read_state_dict(path / "unet", weights)
        load_checked(unet, state, str(path / "unet"), assign=True)
        return cls(unet.eval(), cfg, vae, text_encoder)
