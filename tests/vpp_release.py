"""A tiny VPP release in VPP's exact on-disk layout and key names (importable: tests/ is on sys.path).

- `svd/`: a diffusers `StableVideoDiffusionPipeline` folder — `model_index.json`, `unet/` (fp16-variant safetensors,
  SVD's released `sample_size` 96 and `num_frames` 25), `vae/` (an `AutoencoderKLTemporalDecoder` as a `.bin`,
  `sample_size` 768), `scheduler/`;
- `clip/`: a HF CLIP text model + tokenizer (the folder VPP gets as `text_encoder_path`), SOT/EOT the largest ids;
- `last.pt`: `torch.save({"model": state_dict, "args": DictConfig})` with VPP's keys `Video_Former.*`,
  `model.inner_model.*` (incl. the never-used `pos_emb`, `goal_emb.*`, `proprio_emb.*`), `language_goal.clip_rn50.*`
  (fp16 text tower + a visual tower) and `TVP_encoder.text_encoder.*` (incl. an old `position_ids` buffer).

The head weights are built from VPP's parameter shapes (`vpp_reference`), not from our modules.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from vampo.models.presets import AGMConfig
from vpp_reference import (
    clip_text_shapes,
    random_state,
    tiny_bpe_vocab,
    vpp_converted,
    vpp_inner_model_shapes,
    vpp_video_former_shapes,
)

# Widths (the real ones: 2560-channel features, dim 384, 8 heads × 64, 224 latents, CLIP 512).
FEATURE_DIM = 96  # up_blocks[0] (64) ‖ up_blocks[1] (32) of the tiny UNet below
VF_DIM, VF_DEPTH, VF_HEADS, VF_DIM_HEAD, FRAMES, LATENTS = 32, 2, 2, 16, 16, 2
AGM = AGMConfig(dim=32, goal_dim=48, action_dim=7, num_obs_tokens=FRAMES * LATENTS, chunk=10, encoder_layers=2,
                decoder_layers=2)  # fmt: skip
AGM_HEADS = 8  # VPP's GCDenoiser fixes n_heads = 8
CLIP_WIDTH, GOAL_WIDTH, GOAL_DIM = 32, 64, 48  # HF CLIP width; OpenAI tower width, embedding


@dataclass
class VPPRelease:
    svd: Path
    clip: Path
    policy: Path
    state: dict[str, Tensor]  # what last.pt holds under "model"


def write_clip(path: Path, seed: int = 0):
    """The HF CLIP text folder (config, weights, tokenizer); returns the model."""
    from transformers import CLIPTextConfig, CLIPTextModelWithProjection, CLIPTokenizer

    vocab, merges = tiny_bpe_vocab()
    path.mkdir(parents=True, exist_ok=True)
    (path / "vocab.json").write_text(json.dumps(vocab))
    (path / "merges.txt").write_text("#version: 0.2\n" + "\n".join(merges) + "\n")
    tok = CLIPTokenizer(str(path / "vocab.json"), str(path / "merges.txt"), pad_token="<|endoftext|>")
    tok.save_pretrained(str(path))
    cfg = CLIPTextConfig(vocab_size=len(vocab), hidden_size=CLIP_WIDTH, intermediate_size=37, num_hidden_layers=2,
                         num_attention_heads=4, max_position_embeddings=77, projection_dim=16,
                         bos_token_id=vocab["<|startoftext|>"], eos_token_id=vocab["<|endoftext|>"],
                         pad_token_id=vocab["<|endoftext|>"])  # fmt: skip
    torch.manual_seed(seed)
    model = CLIPTextModelWithProjection(cfg).eval()
    model.save_pretrained(str(path))
    return model


def write_svd(path: Path, seed: int = 0) -> None:
    """A StableVideoDiffusionPipeline folder at tiny widths (SVD's released sample sizes and frame count)."""
    from diffusers import AutoencoderKLTemporalDecoder, UNetSpatioTemporalConditionModel

    torch.manual_seed(seed)
    unet = UNetSpatioTemporalConditionModel(
        sample_size=96, in_channels=8, out_channels=4,
        down_block_types=("CrossAttnDownBlockSpatioTemporal",) * 3 + ("DownBlockSpatioTemporal",),
        up_block_types=("UpBlockSpatioTemporal",) + ("CrossAttnUpBlockSpatioTemporal",) * 3,
        block_out_channels=(32, 32, 32, 64), addition_time_embed_dim=32, projection_class_embeddings_input_dim=96,
        layers_per_block=1, cross_attention_dim=2 * CLIP_WIDTH, transformer_layers_per_block=1,
        num_attention_heads=(1, 1, 1, 2), num_frames=25,
    )  # fmt: skip
    unet.half().save_pretrained(str(path / "unet"), variant="fp16", safe_serialization=True)
    vae = AutoencoderKLTemporalDecoder(
        in_channels=3, out_channels=3, down_block_types=("DownEncoderBlock2D",) * 4, block_out_channels=(32,) * 4,
        layers_per_block=1, latent_channels=4, sample_size=768, scaling_factor=0.18215,
    )  # fmt: skip
    vae.save_pretrained(str(path / "vae"), safe_serialization=False)  # diffusion_pytorch_model.bin
    (path / "scheduler").mkdir()
    (path / "scheduler" / "scheduler_config.json").write_text(json.dumps({"_class_name": "EulerDiscreteScheduler"}))
    (path / "model_index.json").write_text(json.dumps({
        "_class_name": "StableVideoDiffusionPipeline", "unet": ["diffusers", "UNetSpatioTemporalConditionModel"],
        "vae": ["diffusers", "AutoencoderKLTemporalDecoder"], "scheduler": ["diffusers", "EulerDiscreteScheduler"],
    }))  # fmt: skip


def vpp_state(text_model, seed: int = 0) -> dict[str, Tensor]:
    """VPP_Policy.state_dict() at the widths above: every key VPP's checkpoint holds."""
    vf = random_state(vpp_video_former_shapes(FEATURE_DIM, VF_DIM, VF_DEPTH, VF_HEADS, VF_DIM_HEAD, FRAMES, LATENTS),
                      seed)  # fmt: skip
    inner = random_state(vpp_inner_model_shapes(AGM), seed + 1)
    vocab = len(tiny_bpe_vocab()[0])
    goal = random_state(clip_text_shapes(vocab=vocab, ctx=77, width=GOAL_WIDTH, layers=1, embed=GOAL_DIM), seed + 2)
    g = torch.Generator().manual_seed(seed + 3)
    goal["token_embedding.weight"] = 0.5 * torch.randn(vocab, GOAL_WIDTH, generator=g)
    goal["positional_embedding"] = 0.1 * torch.randn(77, GOAL_WIDTH, generator=g)
    fp16 = vpp_converted(goal)  # what build_model's convert_weights leaves: fp16 tensors where it converts
    goal = {k: v.half() if not torch.equal(v, goal[k]) or k == "text_projection" else v for k, v in fp16.items()}
    goal["visual.conv1.weight"] = torch.randn(8, 3, 4, 4, generator=g).half()
    goal["visual.proj"] = torch.randn(8, GOAL_DIM, generator=g).half()
    goal["logit_scale"] = torch.tensor(4.6052)
    text = dict(text_model.state_dict())
    text["text_model.embeddings.position_ids"] = torch.arange(77)[None]  # transformers < 4.31 saved it
    state = {}
    for prefix, part in (("Video_Former.", vf), ("model.inner_model.", inner), ("language_goal.clip_rn50.", goal),
                         ("TVP_encoder.text_encoder.", text)):  # fmt: skip
        state.update({prefix + k: v.detach().clone() for k, v in part.items()})
    return state


def vpp_args():
    """VPP's hydra config (the parts the converter reads, and some it does not), as the real DictConfig."""
    from omegaconf import OmegaConf

    return OmegaConf.create({
        "act_seq_len": 10, "obs_seq_len": 1, "seed": 242,
        "model": {"_target_": "policy_models.VPP_policy.VPP_Policy", "latent_dim": VF_DIM, "Former_depth": VF_DEPTH,
                  "Former_heads": VF_HEADS, "Former_dim_head": VF_DIM_HEAD, "Former_num_time_embeds": FRAMES,
                  "num_latents": FRAMES * LATENTS, "use_all_layer": True, "extract_layer_idx": 1,
                  "action_seq_len": "${act_seq_len}", "num_sampling_steps": 10, "sigma_min": 0.001, "sigma_max": 80,
                  "sigma_data": 0.5, "optimizer": {"betas": [0.9, 0.9], "learning_rate": 1e-4}},
    })  # fmt: skip


def write_vpp_release(root: Path, seed: int = 0) -> VPPRelease:
    """The three inputs of `vampo convert vpp` under `root`."""
    root.mkdir(parents=True, exist_ok=True)
    text_model = write_clip(root / "clip", seed)
    write_svd(root / "svd", seed)
    state = vpp_state(text_model, seed)
    torch.save({"model": state, "args": vpp_args()}, root / "last.pt")
    return VPPRelease(svd=root / "svd", clip=root / "clip", policy=root / "last.pt", state=state)
