"""`vampo convert vpp`: a VPP (or VAMPO) release → one self-contained `VideoActionPolicy` folder (docs/design.md §13).

Inputs, as VPP's code reads them:
- `svd_dir`: the diffusers `StableVideoDiffusionPipeline` folder of the video model (`unet/`, `vae/`; safetensors
  or `.bin`, fp16 variants; VAMPO's release: the same layout with its post-trained UNet);
- `policy_pt`: VPP's `torch.save({"model": state_dict, "args": cfg})` (`{step}_{loss}.pt`, `last.pt`), keys
  `Video_Former.*`, `model.inner_model.*` (the network in its `GCDenoiser`), `language_goal.clip_rn50.*` (OpenAI
  CLIP, the goal) and `TVP_encoder.text_encoder.*` (the HF CLIP text model of the video model's conditioning);
- `clip_dir`: the HF CLIP text folder VPP is given as `text_encoder_path` (its config and tokenizer).

Every source key is mapped or listed as dropped (never-used parameters); any other key is an error naming it.
Widths come from the tensors and the UNet's config; the few that no tensor holds (attention heads, chunk length,
captured up-blocks) from the checkpoint's `args`, else VPP's fixed values. The output folder appears only
complete: it is written beside `out_dir` and renamed into place.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

from torch import Tensor

from vampo.models.checkpoint import CONFIG, load_checked, read_json
from vampo.models.presets import SVD_VPM, VPP_POLICY, AGMConfig, VideoFormerConfig
from vampo.models.vpp.checkpoint import load_vpp_checkpoint

log = logging.getLogger(__name__)

VF, AGM, GOAL, TEXT = "Video_Former.", "model.inner_model.", "language_goal.clip_rn50.", "TVP_encoder.text_encoder."
GROUPS = (VF, AGM, GOAL, TEXT)
VPP_AGM_HEADS = 8  # VPP's GCDenoiser builds its DiffusionTransformer with n_heads=8 whatever the config says
CONVERSION_JSON = "conversion.json"


def _arg(args: dict[str, Any] | None, *paths: str, default: Any) -> Any:
    """The first of the dotted `paths` present in VPP's `args` (its hydra config), else `default`."""
    for dotted in paths:
        node: Any = args
        for part in dotted.split("."):
            node = node.get(part) if isinstance(node, dict) else None
        if node is not None and not (isinstance(node, str) and node.startswith("${")):
            return node
    return default


def _layer_count(state: dict[str, Tensor], prefix: str) -> int:
    ids = {int(m.group(1)) for k in state if (m := re.match(re.escape(prefix) + r"(\d+)\.", k))}
    if ids != set(range(len(ids))):
        raise ValueError(f"layers {sorted(ids)} under {prefix!r} are not numbered 0…n−1")
    return len(ids)


def _need(state: dict[str, Tensor], key: str, ndim: int, source: str) -> Tensor:
    if key not in state:
        raise ValueError(f"{source}: missing key {key!r}")
    t = state[key]
    if t.ndim != ndim:
        raise ValueError(f"{source}: key {key!r} has shape {tuple(t.shape)}, expected {ndim} dimensions")
    return t


def video_former_config(vf: dict[str, Tensor], args: dict[str, Any] | None, source: str) -> VideoFormerConfig:
    """VPP's Video Former widths from its tensors (heads from `args.model.Former_heads`, VPP's default 8)."""
    p = VF
    hidden, input_dim = _need(vf, "goal_emb.0.weight", 2, source + ":" + p).shape
    dim = _need(vf, "goal_emb.2.weight", 2, source + ":" + p).shape[0]
    frames, latents, lat_dim = _need(vf, "latents", 3, source + ":" + p).shape
    inner = _need(vf, "layers.0.0.to_q.weight", 2, source + ":" + p).shape[0]
    ff = _need(vf, "layers.0.2.1.weight", 2, source + ":" + p).shape[0]
    heads = int(_arg(args, "model.Former_heads", default=8))
    if lat_dim != dim or ff % dim or inner % heads:
        raise ValueError(f"{source}: inconsistent Video Former widths (goal_emb → {dim}, latents {lat_dim}, "
                         f"to_q {inner} for {heads} heads, FFN {ff})")  # fmt: skip
    return VideoFormerConfig(arch="vpp", input_dim=int(input_dim), mlp_hidden_dim=int(hidden), dim=int(dim),
                             num_latents=int(latents), num_frames=int(frames), heads=heads, latent_dim=int(inner),
                             depth=_layer_count(vf, "layers."), ff_mult=ff // dim)  # fmt: skip


def agm_config(inner: dict[str, Tensor], vf: VideoFormerConfig, args: dict[str, Any] | None, source: str) -> AGMConfig:
    """VPP's action head widths from its tensors; chunk length from `args` (VPP: 10)."""
    p = source + ":" + AGM
    dim, obs_dim = _need(inner, "tok_emb.weight", 2, p).shape
    goal_dim = _need(inner, "lang_emb.0.weight", 2, p).shape[1]
    action_dim = _need(inner, "action_emb.weight", 2, p).shape[1]
    ff = _need(inner, "encoder.blocks.0.mlp.c_fc.weight", 2, p).shape[0]
    if obs_dim != vf.dim:
        raise ValueError(f"{source}: key {AGM}tok_emb.weight reads {obs_dim}-wide tokens but the Video Former "
                         f"gives {vf.dim}")  # fmt: skip
    chunk = int(_arg(args, "act_seq_len", "model.action_seq_len", "model.act_window_size", default=10))
    base = VPP_POLICY.agm
    return dataclasses.replace(
        base, dim=int(dim), heads=VPP_AGM_HEADS, encoder_layers=_layer_count(inner, "encoder.blocks."),
        decoder_layers=_layer_count(inner, "decoder.blocks."), num_obs_tokens=vf.num_frames * vf.num_latents,
        goal_dim=int(goal_dim), chunk=chunk, action_dim=int(action_dim), ff_mult=ff // dim,
        num_steps=int(_arg(args, "model.num_sampling_steps", default=base.num_steps)),
        sigma_min=float(_arg(args, "model.sigma_min", default=base.sigma_min)),
        sigma_max=float(_arg(args, "model.sigma_max", default=base.sigma_max)),
        sigma_data=float(_arg(args, "model.sigma_data", default=base.sigma_data)),
    )  # fmt: skip


def split_keys(state: dict[str, Tensor], source: str) -> dict[str, dict[str, Tensor]]:
    """The checkpoint's tensors by module (prefix stripped); an unknown prefix or a missing module is an error."""
    groups: dict[str, dict[str, Tensor]] = {g: {} for g in GROUPS}
    unknown = []
    for k, v in state.items():
        g = next((g for g in GROUPS if k.startswith(g)), None)
        if g is None:
            unknown.append(k)
        else:
            groups[g][k[len(g) :]] = v
    if unknown:
        shown = ", ".join(sorted(unknown)[:8]) + (f" … and {len(unknown) - 8} more" if len(unknown) > 8 else "")
        raise ValueError(f"{source}: unexpected key(s) {shown}: not part of VPP's policy ({', '.join(GROUPS)})")
    empty = [g for g in GROUPS if not groups[g]]
    if empty:
        raise ValueError(f"{source}: no keys under {', '.join(empty)}: not a complete VPP policy checkpoint")
    return groups


def _strict(module: Any, state: dict[str, Tensor], prefix: str, source: str) -> None:
    """Load `state` into `module` strictly; errors name the full source keys."""
    try:
        load_checked(module, state, f"{source}:{prefix}*")
    except ValueError as e:
        raise ValueError(str(e).replace(": checkpoint does not match", f" (keys relative to {prefix!r}): "
                                        "checkpoint does not match")) from e  # fmt: skip


def convert_vpp_checkpoint(
    policy_pt: str | Path, svd_dir: str | Path, clip_dir: str | Path, out_dir: str | Path
) -> Path:
    """Convert VPP's release into a policy folder `VideoActionPolicy.from_pretrained(out_dir)` loads alone."""
    from vampo.models.policy import VideoActionPolicy
    from vampo.models.text import CLIPText
    from vampo.models.vpm import VideoPredictionModel
    from vampo.models.vpp.clip_text import UNUSED_CLIP_PREFIXES, OpenAICLIPText
    from vampo.models.vpp.transformer import UNUSED_VPP_KEYS

    policy_pt, svd_dir, clip_dir, out_dir = Path(policy_pt), Path(svd_dir), Path(clip_dir), Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise FileExistsError(f"convert: output folder {out_dir} exists and is not empty; give a new --out")
    for name, folder in (("--svd", svd_dir), ("--clip", clip_dir)):
        if not folder.is_dir():
            raise FileNotFoundError(f"convert {name}: folder not found: {folder}")
    src = str(policy_pt)
    state, args = load_vpp_checkpoint(policy_pt)
    groups = split_keys(state, src)

    dropped = [AGM + k for k in groups[AGM] if k.startswith(UNUSED_VPP_KEYS)]
    dropped += [GOAL + k for k in groups[GOAL] if k.startswith(UNUSED_CLIP_PREFIXES)]
    # transformers < 4.31 saved CLIP's position ids (a constant arange) as a buffer; current ones do not.
    dropped += [TEXT + k for k in groups[TEXT] if k.endswith("embeddings.position_ids")]
    inner = {k: v for k, v in groups[AGM].items() if AGM + k not in dropped}
    text_state = {k: v for k, v in groups[TEXT].items() if TEXT + k not in dropped}

    # The video model's conditioning: VPP's (256² frames, 16 frames, ids [4, 127, 0], nearest, CLIP 20 tokens ×2),
    # with the widths of the CLIP text model it was trained with.
    text = CLIPText.from_pretrained(clip_dir, max_length=SVD_VPM.cond.text_tokens)
    _strict(text.model, text_state, TEXT, src)
    vf_cfg = video_former_config(groups[VF], args, src)
    unet_cfg = read_json(svd_dir / "unet" / CONFIG)
    cross = unet_cfg.get("cross_attention_dim")
    if not isinstance(cross, int) or cross % text.dim:
        raise ValueError(f"{svd_dir / 'unet' / 'config.json'}: cross_attention_dim {cross!r} is not a multiple of "
                         f"the CLIP text width {text.dim} ({clip_dir})")  # fmt: skip
    vae_cfg = read_json(svd_dir / "vae" / CONFIG)
    vae_factor = 2 ** (len(vae_cfg.get("block_out_channels", [0] * 4)) - 1)
    idx = int(_arg(args, "model.extract_layer_idx", default=1))
    all_layers = bool(_arg(args, "model.use_all_layer", default=True))
    cond = dataclasses.replace(
        SVD_VPM.cond, text_dim=text.dim, text_repeat=cross // text.dim,
        # VPP's diffusion_extract.py: height = width = unet.sample_size · vae_scale_factor // 3 (96 · 8 // 3 = 256)
        image_size=int(unet_cfg.get("sample_size", 96)) * vae_factor // 3, num_frames=vf_cfg.num_frames,
        first_latent_scale=1 / float(vae_cfg.get("scaling_factor", 0.18215)),
        feature_blocks=tuple(range(idx + 1)) if all_layers else (idx,),
    )  # fmt: skip
    vpm = VideoPredictionModel.from_pretrained(svd_dir, cond=cond)
    vpm.text_encoder = text.requires_grad_(False)
    if vf_cfg.input_dim != vpm.cfg.feature_dim:
        raise ValueError(f"{src}: key {VF}goal_emb.0.weight reads {vf_cfg.input_dim}-channel features, but the UNet "
                         f"of {svd_dir} gives {vpm.cfg.feature_dim} (up_blocks {cond.feature_blocks})")  # fmt: skip

    try:
        goal = OpenAICLIPText.from_state_dict(groups[GOAL], tokenizer=text.tokenizer)
    except ValueError as e:
        raise ValueError(f"{src}: {GOAL}*: {e}") from e
    cfg = dataclasses.replace(VPP_POLICY, video_former=vf_cfg, agm=agm_config(inner, vf_cfg, args, src))
    policy = VideoActionPolicy(vpm, cfg, text, goal)
    _strict(policy.video_former, groups[VF], VF, src)
    _strict(policy.agm.net, inner, AGM, src)

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        policy.save_pretrained(tmp)
        record = {
            "format": 1,
            "sources": {
                "policy": str(policy_pt.resolve()),
                "svd": str(svd_dir.resolve()),
                "clip": str(clip_dir.resolve()),
            },  # fmt: skip
            "mapped": {g: len(groups[g]) - sum(d.startswith(g) for d in dropped) for g in GROUPS},
            "dropped": sorted(dropped),
            "args": args,
        }
        (tmp / CONVERSION_JSON).write_text(json.dumps(record, indent=1, default=str) + "\n")
        if out_dir.exists():
            out_dir.rmdir()  # empty (checked above)
        tmp.rename(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("converted %s + %s → %s (%d keys mapped, %d dropped)", policy_pt, svd_dir, out_dir,
             sum(record["mapped"].values()), len(dropped))  # fmt: skip
    return out_dir
