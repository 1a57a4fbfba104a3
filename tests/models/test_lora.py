"""LoRA on the VPM: y = W x + (α/r)·B A x starts as the base model, trains only A and B, and merges back into a
plain diffusers UNet computing the same function."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from vampo.models.lora import LoRAConfig, LoRALinear, add_lora, lora_parameter_count, merge_lora
from vampo.models.presets import TINY_VPM
from vampo.models.vpm import VideoPredictionModel


def test_lora_linear_is_the_formula():
    torch.manual_seed(0)
    base = nn.Linear(6, 5)
    layer = LoRALinear(base, rank=2, alpha=4.0, generator=torch.Generator().manual_seed(1))
    x = torch.randn(3, 6)
    assert torch.equal(layer(x), base(x))  # B = 0 at the start
    with torch.no_grad():
        layer.lora_B.normal_()
    want = x @ base.weight.t() + base.bias + 2.0 * (x @ layer.lora_A.t() @ layer.lora_B.t())  # α/r = 2
    torch.testing.assert_close(layer(x), want)


def _vpm_and_inputs():
    torch.manual_seed(0)
    vpm = VideoPredictionModel.from_config(TINY_VPM, with_vae=False).eval()
    f, c, h, w = vpm.latent_shape()
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1, 2, c, h, w, generator=g)
    cond = {"first_latent": x[:, 0], "text": torch.randn(1, 1, vpm.cfg.cond.text_dim, generator=g)}
    return vpm, x, torch.tensor([2.0]), cond


def test_adapters_start_as_the_base_model_train_alone_and_merge_to_the_same_function():
    vpm, x, sigma, cond = _vpm_and_inputs()
    with torch.no_grad():
        before = vpm(x, sigma, cond)
    total = sum(p.numel() for p in vpm.unet.parameters())
    n = add_lora(vpm.unet, LoRAConfig(rank=2), seed=0)
    trainable = [p for p in vpm.unet.parameters() if p.requires_grad]
    assert n > 0 and sum(p.numel() for p in trainable) == lora_parameter_count(vpm.unet) < total / 10
    with torch.no_grad():
        torch.testing.assert_close(vpm(x, sigma, cond), before, rtol=1e-5, atol=1e-6)  # B = 0: the base model
        for m in vpm.unet.modules():
            if isinstance(m, LoRALinear):
                m.lora_B.normal_(std=0.1)
        adapted = vpm(x, sigma, cond)
    assert (adapted - before).abs().max() > 1e-3  # the adapters change the function
    assert merge_lora(vpm.unet) == n
    assert not any(isinstance(m, LoRALinear) for m in vpm.unet.modules())
    keys = set(vpm.unet.state_dict())
    assert keys == set(VideoPredictionModel.from_config(TINY_VPM, with_vae=False).unet.state_dict())  # plain again
    with torch.no_grad():
        torch.testing.assert_close(vpm(x, sigma, cond), adapted, rtol=1e-5, atol=1e-5)


def test_bad_lora_settings_name_the_key():
    vpm, *_ = _vpm_and_inputs()
    with pytest.raises(ValueError, match="lora.rank"):
        LoRAConfig(rank=-1).validate()
    with pytest.raises(ValueError, match="lora.targets"):
        add_lora(vpm.unet, LoRAConfig(rank=2, targets=("no_such_layer",)))
