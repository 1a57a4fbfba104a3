"""First-step VPM features via forward hooks on the UNet's up-blocks (VPP's "predictive visual representation").

`capture_features(vpm)` is a context manager: during ANY denoiser call inside it (a bare `vpm(x, σ, cond)`,
or the first step of `hybrid_sample` in a GRPO rollout) the outputs of the chosen up-blocks are recorded —
the UNet's own forward runs unchanged. The feature of one call is

    up_blocks[i] outputs, resized to the largest of them and concatenated over channels → (B, F, C_feat, h_f, w_f)

VPP (svd preset, 256² frames, 32² latents): up_blocks[0] 1280 × 8² (upsampled ×2, nearest) ‖ up_blocks[1]
1280 × 16² → (B, 16, 2560, 16, 16). Tiny preset (64² frames, 16² latents): 64 × 8² ↑ ‖ 32 × 16² → (B, 8, 96, 16, 16).

With `early_exit=True` (feature extraction only, as VPP's `step_unet` does) the UNet stops right after the last
captured up-block: the rest of the up path and the output convolutions never run, and the call returns nothing.
For the Video Former the maps become tokens (B, F, h_f·w_f, C_feat); two cameras go through the VPM as one
batch and are concatenated along tokens → (B, F, 2·h_f·w_f, C_feat) (VPP's `extract_predictive_feature`).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from vampo.diffusion.noise import Generators, repeat_rows
from vampo.models.vpm import VideoPredictionModel


class _Captured(Exception):  # noqa: N818 — control flow, not an error: the features are in, stop the UNet
    pass


class capture_features:  # noqa: N801 — used as a context manager, like torch.no_grad
    """Record the chosen up-block outputs of the UNet calls made inside the `with` block.

    `features` is the feature of the first call (B, F, C_feat, h, w); `all_features` lists every call's
    when `first_only=False`. Captured tensors are detached unless `detach=False`. `early_exit` stops the first
    UNet call after its last captured block and leaves the `with` block there (statements after it are skipped).
    """

    def __init__(
        self, vpm: VideoPredictionModel, first_only: bool = True, detach: bool = True, early_exit: bool = False
    ):
        self.vpm = vpm
        self.early_exit = early_exit
        self.blocks = tuple(vpm.cfg.cond.feature_blocks)
        self.mode = vpm.cfg.cond.feature_resize
        self.first_only = first_only
        self.detach = detach
        self.all_features: list[Tensor] = []
        self._handles: list = []
        self._current: dict[int, Tensor] | None = None
        self._bf: tuple[int, int] | None = None
        n = len(vpm.unet.up_blocks)
        bad = [i for i in self.blocks if not 0 <= i < n]
        if bad or not self.blocks:
            raise ValueError(f"feature_blocks {self.blocks} must be indices into the UNet's {n} up_blocks")

    @property
    def features(self) -> Tensor:
        if not self.all_features:
            raise RuntimeError("no UNet call was made inside capture_features(); nothing was captured")
        return self.all_features[0]

    def _active(self) -> bool:
        return not (self.first_only and self.all_features)

    def _pre(self, module, args, kwargs) -> None:
        sample = args[0] if args else kwargs["sample"]
        self._bf = (sample.shape[0], sample.shape[1])  # (B, F) of the (B, F, 2C, h, w) UNet input
        self._current = {} if self._active() else None

    def _block_hook(self, i: int):
        def hook(module, args, output) -> None:
            if self._current is not None:
                self._current[i] = output.detach() if self.detach else output  # (B·F, C_i, h_i, w_i)
                if self.early_exit and i == max(self.blocks):
                    self._finish()
                    raise _Captured

        return hook

    def _post(self, module, args, kwargs, output) -> None:
        if self._current is not None:
            self._finish()

    def _finish(self) -> None:
        maps = [self._current[i] for i in self.blocks]
        size = max((m.shape[-2:] for m in maps), key=lambda s: s[0] * s[1])
        maps = [
            m if m.shape[-2:] == size else F.interpolate(m, size=tuple(size), mode=self.mode) for m in maps
        ]  # each (B·F, C_i, h, w)
        feat = torch.cat(maps, dim=1)  # (B·F, C_feat, h, w)
        b, f = self._bf
        self.all_features.append(feat.reshape(b, f, *feat.shape[1:]))  # (B, F, C_feat, h, w)
        self._current = None

    def __enter__(self) -> capture_features:
        unet = self.vpm.unet
        self._handles.append(unet.register_forward_pre_hook(self._pre, with_kwargs=True))
        self._handles.append(unet.register_forward_hook(self._post, with_kwargs=True))
        for i in self.blocks:
            self._handles.append(unet.up_blocks[i].register_forward_hook(self._block_hook(i)))
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        for h in self._handles:
            h.remove()
        self._handles.clear()
        return exc_type is _Captured  # the early exit ends the `with` block, not the program


def feature_tokens(features: Tensor) -> Tensor:
    """(B, F, C, h, w) feature maps → (B, F, h·w, C) tokens (row-major over h, w)."""
    b, f, c, h, w = features.shape
    return features.reshape(b, f, c, h * w).transpose(2, 3)  # (B, F, h·w, C)


def pool_features(features: Tensor, pool: int) -> Tensor:
    """(B, F, C, h, w) → (B, F, C, h/pool, w/pool): the mean of each pool × pool cell (pool 1: unchanged)."""
    if pool == 1:
        return features
    b, f, c, h, w = features.shape
    if pool < 1 or h % pool or w % pool:
        raise ValueError(f"feature_pool {pool} must be >= 1 and divide the {h}×{w} feature map")
    pooled = F.avg_pool2d(features.reshape(b * f, c, h, w), pool)  # (B·F, C, h/p, w/p)
    return pooled.reshape(b, f, c, h // pool, w // pool)


@dataclass
class FirstStep:
    """Result of one first-step VPM call."""

    features: Tensor  # (B, F, C_feat, h_f, w_f) up-block features
    denoised: Tensor | None  # (B, F, C, h, w) D(x_T; σ_0, c), the one-step prediction; None after an early exit
    x: Tensor  # (B, F, C, h, w) the x_T it was computed from


def _autocast(device: torch.device):
    """fp16 autocast on CUDA (VPP extracts features in fp16); a no-op elsewhere."""
    return torch.autocast("cuda", dtype=torch.float16) if device.type == "cuda" else contextlib.nullcontext()


def first_step(
    vpm: VideoPredictionModel,
    cond: dict[str, Tensor],
    generator: Generators = None,
    x: Tensor | None = None,
    num_frames: int | None = None,
    features_only: bool = False,
) -> FirstStep:
    """ONE UNet forward at the first σ of the sampling schedule from x_T = σ_0·ε (no CFG): VPP's features.

    `features_only` stops the UNet after the last captured up-block (VPP's extractor; `denoised` is then None)."""
    b = cond["first_latent"].shape[0]
    if x is None:
        x = vpm.initial_noise(b, generator, num_frames)
    sigma0 = vpm.sigmas(x.device)[0]
    denoised = None
    with _autocast(x.device), capture_features(vpm, early_exit=features_only) as cap:
        denoised = vpm(x, sigma0, cond)
    return FirstStep(features=cap.features.float(), denoised=denoised, x=x)


def camera_tokens(
    vpm: VideoPredictionModel,
    first_latents: list[Tensor],
    text: Tensor,
    generator: Generators = None,
    num_frames: int | None = None,
    pool: int = 1,
    clips_per_call: int = 0,
) -> Tensor:
    """First-step tokens of several cameras, batched through the VPM and concatenated along tokens.

    first_latents: one (B, C, h, w) scaled latent per camera (static first); text (B, L, D_text).
    Returns (B, F, n_cams·(h_f/pool)·(w_f/pool), C_feat): each map average-pooled over pool × pool cells.
    Each camera gets its own x_T draw; with one generator per env, env i's generator draws its cameras' in order.
    `clips_per_call` > 0 runs the UNet on at most that many of the n·B clips at a time, from the x_T drawn for all
    of them first: the same features (and draws) as one call, for less memory traffic — on CPUs the cost per clip
    grows with the batch once activations outgrow the caches (docs/design.md).
    """
    n = len(first_latents)
    b = first_latents[0].shape[0]
    cond = vpm.make_cond(torch.cat(first_latents, dim=0), text.repeat(n, 1, 1))  # camera-major (n·B, …)
    generator = repeat_rows(generator, n)
    if clips_per_call <= 0 or n * b <= clips_per_call:
        feats = first_step(vpm, cond, generator, num_frames=num_frames, features_only=True).features
    else:
        x = vpm.initial_noise(n * b, generator, num_frames)
        feats = torch.cat([
            first_step(vpm, {k: v[i : i + clips_per_call] for k, v in cond.items()}, x=x[i : i + clips_per_call],
                       features_only=True).features
            for i in range(0, n * b, clips_per_call)
        ])  # fmt: skip
    tokens = feature_tokens(pool_features(feats, pool))  # (n·B, F, h·w / pool², C)
    return torch.cat(tokens.split(b, dim=0), dim=2)  # (B, F, n·h·w, C)
