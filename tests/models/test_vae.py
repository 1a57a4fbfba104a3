"""VAE: both diffusers classes at tiny size, scaling-factor helpers, checked save/load."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from vampo.models.presets import TINY_VPM, VAEConfig
from vampo.models.vae import build_vae, decode, encode, encode_video, frames_to_tensor, load_vae, vae_config_of

TEMPORAL_TINY = VAEConfig(kind="temporal", block_out_channels=(32, 32, 32), layers_per_block=1, scaling_factor=0.5)


def test_frames_to_tensor_range_and_shape():
    frames = torch.zeros(2, 7, 9, 9, 3, dtype=torch.uint8)
    frames[..., 0] = 255
    x = frames_to_tensor(frames, 64)
    assert x.shape == (2, 7, 3, 64, 64)
    assert torch.allclose(x[:, :, 0], torch.ones(())) and torch.allclose(x[:, :, 1], -torch.ones(()))
    with pytest.raises(ValueError, match="uint8"):
        frames_to_tensor(frames.float(), 64)


@pytest.mark.parametrize("cfg", [TINY_VPM.vae, TEMPORAL_TINY], ids=["kl", "temporal"])
def test_encode_decode_shapes_and_scaling(cfg):
    torch.manual_seed(0)
    vae = build_vae(cfg).eval()
    assert vae_config_of(vae) == cfg
    x = torch.rand(1, 2, 3, 64, 64) * 2 - 1
    with torch.no_grad():
        z = encode_video(vae, x)
        assert z.shape == (1, 2, 4, 16, 16) == (1, 2, cfg.latent_channels, 64 // cfg.downsample, 64 // cfg.downsample)
        raw = vae.encode(x[0]).latent_dist.mode()
        assert torch.allclose(z[0], raw * cfg.scaling_factor)  # stored latents are × scaling factor
        y = decode(vae, z)
        assert y.shape == (1, 2, 3, 64, 64) and y.abs().max() <= 1
        y_raw = vae.decode(raw, num_frames=2).sample if cfg.kind == "temporal" else vae.decode(raw).sample
        assert torch.allclose(y[0], y_raw.clamp(-1, 1), atol=1e-5)


def test_vae_forward_backward():
    vae = build_vae(TINY_VPM.vae)
    x = torch.rand(2, 3, 64, 64) * 2 - 1
    z = vae.encode(x).latent_dist.sample()
    loss = (vae.decode(z).sample - x).abs().mean()
    loss.backward()
    assert all(p.grad is not None for p in vae.parameters() if p.requires_grad)


def test_save_load_bit_identical(tmp_path):
    torch.manual_seed(0)
    vae = build_vae(TINY_VPM.vae).eval()
    vae.save_pretrained(tmp_path / "vae")
    assert (tmp_path / "vae" / "diffusion_pytorch_model.safetensors").is_file()
    back = load_vae(tmp_path / "vae", expected=TINY_VPM.vae)
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(encode(vae, x), encode(back, x))


def test_malformed_vae_checkpoints(tmp_path):
    vae = build_vae(TINY_VPM.vae)
    folder = tmp_path / "vae"
    vae.save_pretrained(folder)
    weights = folder / "diffusion_pytorch_model.safetensors"
    with pytest.raises(ValueError, match="scaling_factor: expected 2.0"):
        load_vae(folder, expected=VAEConfig(scaling_factor=2.0))
    state = load_file(str(weights))
    key = "encoder.conv_in.weight"
    state[key] = torch.zeros(1, 2, 3)
    dropped = "decoder.conv_out.bias"
    del state[dropped]
    save_file(state, str(weights))
    with pytest.raises(ValueError) as e:
        load_vae(folder)
    assert key in str(e.value) and dropped in str(e.value) and "shape" in str(e.value)
    weights.unlink()
    with pytest.raises(FileNotFoundError, match="diffusion_pytorch_model.safetensors"):
        load_vae(folder)
    cfg = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**cfg, "_class_name": "UNet2DModel"}))
    with pytest.raises(ValueError, match="_class_name"):
        load_vae(folder)
