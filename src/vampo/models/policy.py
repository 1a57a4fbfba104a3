"""The video action model: VPM first-step features → Video Former → AGM action chunk (VPP's policy).

    obs (static + gripper frames), instruction
      └─ VAE encode → first-frame latents z_0 (one per camera)
      └─ text encoder → tokens (B, L, D_text) for the VPM, goal (B, D_goal) for the AGM
    z_0, tokens ──VPM, ONE forward at σ_0 from x_T──► up-block features (B, F, n_cams·h·w, C_feat)
               ──Video Former──► (B, F·L, D) ──AGM (10 Euler steps)──► actions (B, K, 7)

Checkpoint folder: `vpm/` (VPM layout, with `text_encoder/` + `tokenizer/` for CLIP), `video_former/`, `agm/`
(config.json + model.safetensors), `goal_encoder/` when the goal is OpenAI CLIP's (VPP) and `vampo_policy.json`
(the `PolicyConfig`, and instead of `vpm/` optionally the key "vpm": a VPM folder's path relative to this one).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from vampo.config import config_diff, config_to_dict
from vampo.diffusion.noise import Generators
from vampo.models.agm import ActionGenerationModel
from vampo.models.checkpoint import (
    CONFIG,
    META_FORMAT,
    MODULE_WEIGHTS,
    load_checked,
    read_json,
    read_meta_json,
    read_state_dict,
    save_module,
    write_json,
)
from vampo.models.features import camera_tokens
from vampo.models.presets import (
    AGMConfig,
    PolicyConfig,
    VideoFormerConfig,
    config_from_json,
)
from vampo.models.text import TextEncoder, instruction_input
from vampo.models.vae import encode, frames_to_tensor
from vampo.models.video_former import build_video_former
from vampo.models.vpm import VideoPredictionModel

VAMPO_POLICY_JSON = "vampo_policy.json"
GOAL_ENCODER = "goal_encoder"
_GOAL_KEYS = ("vocab_size", "context_length", "width", "heads", "layers", "embed_dim")


def vpm_dir(path: str | Path) -> Path:
    """The VPM folder of policy folder `path`: its own `vpm/`, else the folder its vampo_policy.json's key "vpm"
    names (relative to `path`; written by `save_pretrained(save_vpm=False, vpm_ref=...)`)."""
    path = Path(path)
    if (path / "vpm").is_dir():
        return path / "vpm"
    meta_path = path / VAMPO_POLICY_JSON
    ref = read_json(meta_path).get("vpm") if meta_path.is_file() else None
    if ref is None:
        raise FileNotFoundError(f"policy folder {path} has no vpm/ and its {VAMPO_POLICY_JSON} names no 'vpm' folder")
    if not isinstance(ref, str) or not ref:
        raise ValueError(f"{meta_path}: key 'vpm' must be a folder path, got {ref!r}")
    target = (path / ref).resolve()
    if not target.is_dir():
        raise FileNotFoundError(f"{meta_path}: key 'vpm' names {ref!r}, and {target} is not a folder")
    return target


def _goal_config(raw: dict[str, Any], source: Path) -> dict[str, int]:
    """The widths of a stored OpenAI CLIP text tower, every key present and a positive int."""
    bad = [k for k in _GOAL_KEYS if not isinstance(raw.get(k), int) or isinstance(raw.get(k), bool) or raw[k] < 1]
    extra = sorted(set(raw) - set(_GOAL_KEYS))
    if bad or extra:
        raise ValueError(f"{source}: keys {list(_GOAL_KEYS)} must be positive integers (bad: {bad}; unknown: {extra})")
    return {k: raw[k] for k in _GOAL_KEYS}


def load_goal_encoder(policy_dir: Path) -> nn.Module:
    """VPP's OpenAI CLIP text tower from `policy_dir/goal_encoder/` (config.json + model.safetensors), checked."""
    from vampo.models.vpp.clip_text import OpenAICLIPText

    folder = Path(policy_dir) / GOAL_ENCODER
    if not folder.is_dir():
        raise FileNotFoundError(f"{policy_dir}: no {GOAL_ENCODER}/ folder (VPP's OpenAI CLIP text tower)")
    goal_encoder = OpenAICLIPText.from_config(_goal_config(read_json(folder / CONFIG), folder / CONFIG))
    return load_checked(goal_encoder, read_state_dict(folder, MODULE_WEIGHTS), str(folder)).eval()


def goal_width(cfg: PolicyConfig, text_encoder: TextEncoder, goal_encoder: nn.Module | None) -> int:
    """Width of the AGM's goal vector under `cfg.goal`; raises when the encoder it needs is absent."""
    if cfg.goal == "openai_clip":
        if goal_encoder is None:
            raise ValueError("policy.goal 'openai_clip' needs VPP's OpenAI CLIP text tower (goal_encoder/); convert a "
                             "VPP checkpoint with `vampo convert vpp`")  # fmt: skip
        if text_encoder.kind != "clip":
            raise ValueError("policy.goal 'openai_clip' needs a CLIP-conditioned VPM (its tokenizer and instructions)")
        return int(goal_encoder.config()["embed_dim"])
    if cfg.goal != "text":
        raise ValueError(f"policy.goal must be 'text' or 'openai_clip', got {cfg.goal!r}")
    if goal_encoder is not None:
        raise ValueError("a goal encoder was given but policy.goal is 'text'")
    if text_encoder.kind == "clip":
        return int(text_encoder.model.config.projection_dim)
    return text_encoder.dim


def check_policy_config(cfg: PolicyConfig, vpm: VideoPredictionModel, goal_dim: int | None = None) -> None:
    """Raise naming every field whose value is inconsistent between the VPM, Video Former and AGM."""
    vf, agm = cfg.video_former, cfg.agm
    bad = []
    if vf.input_dim != vpm.cfg.feature_dim:
        bad.append(f"video_former.input_dim {vf.input_dim} != VPM feature width {vpm.cfg.feature_dim}")
    if agm.dim != vf.dim:
        bad.append(f"agm.dim {agm.dim} != video_former.dim {vf.dim}")
    if agm.num_obs_tokens != vf.num_frames * vf.num_latents:
        bad.append(
            f"agm.num_obs_tokens {agm.num_obs_tokens} != video_former frames × latents {vf.num_frames * vf.num_latents}"
        )
    side = vpm.cfg.feature_size
    if cfg.feature_pool < 1 or side % cfg.feature_pool:
        bad.append(f"feature_pool {cfg.feature_pool} does not divide the VPM's {side}×{side} feature map")
    else:
        n_tokens = len(cfg.cameras) * (side // cfg.feature_pool) ** 2
        if vf.num_tokens and vf.num_tokens != n_tokens:
            bad.append(f"video_former.num_tokens {vf.num_tokens} != cameras × pooled map = {n_tokens} feature tokens")
    if goal_dim is not None and agm.goal_dim != goal_dim:
        bad.append(f"agm.goal_dim {agm.goal_dim} != text encoder goal width {goal_dim}")
    if bad:
        raise ValueError("inconsistent policy config: " + "; ".join(bad))


class VideoActionPolicy(nn.Module):
    """VPM (frozen here) + Video Former + AGM; `predict_actions` is the batched closed-loop entry point.

    `goal_encoder` (cfg.goal "openai_clip") is VPP's OpenAI CLIP text tower; it tokenises with the VPM's CLIP
    tokenizer (the same BPE vocabulary).
    """

    # On CPU the VPM's first step runs on at most this many clips at a time (cameras × envs; 0: all at once): the
    # same features, per env 2.2× cheaper than one 128-clip call and 1.2× than a 32-clip one for the tiny VPM on 2
    # cores, where the activations of a big batch outgrow the caches (docs/design.md §12). A GPU takes the whole batch.
    cpu_clips_per_call: int = 8

    def __init__(
        self,
        vpm: VideoPredictionModel,
        cfg: PolicyConfig,
        text_encoder: TextEncoder | None = None,
        goal_encoder: nn.Module | None = None,
    ):
        super().__init__()
        self.text_encoder = text_encoder or vpm.text_encoder_or()
        goal_dim = goal_width(cfg, self.text_encoder, goal_encoder)
        check_policy_config(cfg, vpm, goal_dim)
        self.vpm = vpm
        self.cfg = cfg
        self.goal_encoder = goal_encoder
        if goal_encoder is not None and goal_encoder.tokenizer is None:
            goal_encoder.tokenizer = self.text_encoder.tokenizer
        self._goals: dict[str, Tensor] = {}  # goal vector per instruction (they repeat)
        self.video_former = build_video_former(cfg.video_former)
        self.agm = ActionGenerationModel(cfg.agm)

    def trainable_parameters(self) -> list[nn.Parameter]:
        """Video Former + AGM parameters (the VPM is trained by its own stages)."""
        return list(self.video_former.parameters()) + list(self.agm.parameters())

    # ---------------------------------------------------------------------------------- conditioning

    def text(self, lang: Any) -> tuple[Tensor, Tensor]:
        """(tokens (B, L, D_text), goal (B, D_goal)) from `lang_emb` (B, 384) or, for CLIP, a list of strings."""
        if isinstance(lang, np.ndarray):
            lang = torch.from_numpy(lang)
        tokens, goal = self.text_encoder(lang)
        device = self._device()
        if self.goal_encoder is not None:  # VPP: OpenAI CLIP's encode_text of the instruction
            new = sorted({t for t in lang if t not in self._goals})
            if new:
                with torch.no_grad():
                    self._goals.update(zip(new, self.goal_encoder(new).float(), strict=True))
            goal = torch.stack([self._goals[t] for t in lang])
        return tokens.to(device), goal.to(device)

    def text_of(self, batch: dict[str, Any]) -> tuple[Tensor, Tensor]:
        """`text` of a data batch: its instruction strings `lang` (CLIP) or embeddings `lang_emb` (MiniLM)."""
        return self.text(instruction_input(self.text_encoder, batch))

    def _apply(self, fn, recurse: bool = True):  # .to(device): cached goal vectors are stale afterwards
        self._goals = {}
        return super()._apply(fn, recurse)

    def _device(self) -> torch.device:
        return next(self.agm.parameters()).device

    @torch.no_grad()
    def encode_observation(self, obs_batch: dict[str, Any]) -> list[Tensor]:
        """Scaled first-frame latents, one (B, C, h, w) per camera in `cfg.cameras`, from uint8 (B, H, W, 3)."""
        if self.vpm.vae is None:
            raise ValueError("the policy's VPM has no VAE; load it with with_vae=True to act from pixels")
        size = self.vpm.cfg.cond.image_size  # VPP: 256² for both cameras (never the VAE's sample_size)
        out = []
        for cam in self.cfg.cameras:
            if cam not in obs_batch:
                raise ValueError(f"observation batch is missing camera {cam!r} (has {sorted(obs_batch)})")
            frames = torch.as_tensor(np.asarray(obs_batch[cam]))
            if frames.ndim != 4:
                raise ValueError(f"obs[{cam!r}] must be uint8 (B, H, W, 3), got shape {tuple(frames.shape)}")
            x = frames_to_tensor(frames, size).to(self._device())  # (B, 3, S, S)
            out.append(encode(self.vpm.vae, x))  # (B, C, h, w)
        return out

    def features(self, first_latents: list[Tensor], text_tokens: Tensor, generator: Generators = None,
                 autocast: torch.dtype | None = None) -> Tensor:  # fmt: skip
        """First-step VPM tokens (B, F, n_cams·h·w / feature_pool², C_feat), float32; the VPM runs without gradients,
        under `autocast` (e.g. torch.bfloat16: faster where the CPU or GPU has bf16 units) when given."""
        dev = first_latents[0].device.type
        clips = self.cpu_clips_per_call if dev == "cpu" else 0
        with torch.no_grad(), torch.autocast(dev, dtype=autocast or torch.bfloat16, enabled=autocast is not None):
            return camera_tokens(self.vpm, first_latents, text_tokens, generator, self.cfg.video_former.num_frames,
                                 self.cfg.feature_pool, clips).float()  # fmt: skip

    @property
    def uses_proprio(self) -> bool:
        """The AGM also reads `robot_obs` (B, 15) (tiny preset; VPP's head does not)."""
        return self.cfg.agm.proprio_dim > 0

    def agm_cond(self, feature_tokens: Tensor, goal: Tensor, proprio: Tensor | None = None) -> dict[str, Tensor]:
        """{"tokens": Video Former output (B, F·L, D), "goal": (B, D_goal)[, "proprio": (B, 15)]} for the AGM."""
        cond = {"tokens": self.video_former(feature_tokens.float()), "goal": goal.float()}
        if self.uses_proprio:
            if proprio is None:
                raise ValueError(f"this policy's AGM reads proprioception (proprio_dim={self.cfg.agm.proprio_dim}): "
                                 "pass robot_obs")  # fmt: skip
            cond["proprio"] = torch.as_tensor(proprio).to(self._device(), torch.float32)
        return cond

    def loss(
        self,
        first_latents: list[Tensor],
        text_tokens: Tensor,
        goal: Tensor,
        actions: Tensor,
        generator: torch.Generator | None = None,
        feature_tokens: Tensor | None = None,
        proprio: Tensor | None = None,
    ) -> Tensor:
        """L_action on first-step features (computed here unless given); gradients reach Video Former + AGM."""
        if feature_tokens is None:
            feature_tokens = self.features(first_latents, text_tokens, generator)
        return self.agm.loss(actions, self.agm_cond(feature_tokens, goal, proprio), generator)

    @torch.no_grad()
    def predict_actions(
        self, obs_batch: dict[str, Any], lang_emb_batch: Any, generator: Generators = None,
        feature_order: Tensor | None = None, feature_autocast: torch.dtype | None = None,
    ) -> Tensor:  # fmt: skip
        """Action chunks (B, K, 7) in [−1, 1] for B environments at once (gripper snapped to ±1).

        `obs_batch` holds uint8 (B, H, W, 3) per camera, and `robot_obs` (B, 15) when the AGM reads proprioception.
        `feature_order` (B,), a diagnostic: env i acts on the first-step features of env `feature_order[i]` (its
        own instruction and proprioception kept), which tells whether the policy acts on what its VPM sees.
        `feature_autocast`: the dtype the VPM's first step runs in (`features`); the heads stay float32.
        `generator`: one for the batch, or one per env (each env's x_T and AGM noise then come from its own).
        """
        proprio = None
        if self.uses_proprio:
            if "robot_obs" not in obs_batch:
                raise ValueError(f"observation batch is missing 'robot_obs' (has {sorted(obs_batch)}); this policy's "
                                 "AGM reads proprioception")  # fmt: skip
            proprio = torch.as_tensor(np.asarray(obs_batch["robot_obs"], dtype=np.float32))
        first = self.encode_observation(obs_batch)
        tokens, goal = self.text(lang_emb_batch)
        if tokens.shape[0] != first[0].shape[0]:
            raise ValueError(f"{first[0].shape[0]} observations but {tokens.shape[0]} instructions")
        feats = self.features(first, tokens, generator, feature_autocast)
        if feature_order is not None:
            feats = feats[torch.as_tensor(feature_order, device=feats.device)]
        actions = self.agm.sample(self.agm_cond(feats, goal, proprio), generator)  # (B, K, 7)
        if self.cfg.binarize_gripper:
            actions[..., -1] = torch.where(actions[..., -1] >= 0, 1.0, -1.0)
        return actions

    # ----------------------------------------------------------------------------------- checkpoints

    def save_pretrained(self, path: str | Path, save_vpm: bool = True, vpm_ref: str | Path | None = None) -> None:
        """`path/vpm/`, `path/video_former/`, `path/agm/`, `path/vampo_policy.json`. With `save_vpm=False`,
        `vpm_ref` (the VPM folder these heads were trained on) is recorded as a path relative to `path` instead
        of a copy, and `from_pretrained` loads it from there (one copy of an SVD-size VPM for many heads)."""
        path = Path(path)
        meta: dict[str, Any] = {"format": META_FORMAT, "policy": config_to_dict(self.cfg)}
        if save_vpm:
            self.vpm.save_pretrained(path / "vpm")
        elif vpm_ref is not None:
            path.mkdir(parents=True, exist_ok=True)
            meta["vpm"] = os.path.relpath(Path(vpm_ref).resolve(), path.resolve())
        save_module(path / "video_former", self.video_former, config_to_dict(self.cfg.video_former))
        save_module(path / "agm", self.agm, config_to_dict(self.cfg.agm))
        if self.goal_encoder is not None:
            save_module(path / GOAL_ENCODER, self.goal_encoder, self.goal_encoder.config())
        write_json(path / VAMPO_POLICY_JSON, meta)

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        expected: PolicyConfig | None = None,
        vpm: VideoPredictionModel | None = None,
        clip_path: str | Path | None = None,
    ) -> VideoActionPolicy:
        """Load a policy folder, checked; `vpm` replaces `path/vpm/` (e.g. a post-trained VPM)."""
        path = Path(path)
        if not path.is_dir():
            raise FileNotFoundError(f"policy checkpoint folder not found: {path}")
        meta_path = path / VAMPO_POLICY_JSON
        cfg = config_from_json(PolicyConfig, read_meta_json(meta_path, "policy"), str(meta_path), "policy.")
        if expected is not None:
            diff = config_diff(expected, cfg)
            if diff:
                raise ValueError(f"{path / VAMPO_POLICY_JSON}: policy config mismatch ({'; '.join(diff)})")
        for sub, sub_cfg, cls_cfg in (
            ("video_former", cfg.video_former, VideoFormerConfig),
            ("agm", cfg.agm, AGMConfig),
        ):
            stored = config_from_json(cls_cfg, read_json(path / sub / CONFIG), str(path / sub / CONFIG))
            diff = config_diff(sub_cfg, stored)
            if diff:
                raise ValueError(f"{path / sub / CONFIG}: does not match {VAMPO_POLICY_JSON} ({'; '.join(diff)})")
        if vpm is None:
            vpm = VideoPredictionModel.from_pretrained(vpm_dir(path))
        text = vpm.text_encoder_or(clip_path)
        goal_encoder = None
        if cfg.goal == "openai_clip":
            goal_encoder = load_goal_encoder(path)
        policy = cls(vpm, cfg, text, goal_encoder)
        for sub, module in (("video_former", policy.video_former), ("agm", policy.agm)):
            load_checked(module, read_state_dict(path / sub, MODULE_WEIGHTS), str(path / sub))
        return policy.eval()
