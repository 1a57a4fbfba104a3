"""First-step features: forward hooks on the up-blocks, documented shapes (tiny, and svd on the meta device)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from vampo.diffusion import hybrid_sample
from vampo.models import VideoPredictionModel, camera_tokens, capture_features, feature_tokens, first_step
from vampo.models.features import pool_features
from vampo.models.presets import SVD_VPM, TINY_VPM
from vampo.models.vpm import build_unet


def test_tiny_feature_shape_and_content(tiny_vpm, make_cond):
    cond = make_cond(2)
    x = tiny_vpm.initial_noise(2, torch.Generator().manual_seed(0))
    outs = {}
    hs = [tiny_vpm.unet.up_blocks[i].register_forward_hook(lambda m, a, o, i=i: outs.__setitem__(i, o)) for i in (0, 1)]
    with torch.no_grad(), capture_features(tiny_vpm) as cap:
        d_hooked = tiny_vpm(x, tiny_vpm.sigmas()[0], cond)
    for h in hs:
        h.remove()
    feats = cap.features
    assert feats.shape == (2, 8, TINY_VPM.feature_dim, 16, 16) == (2, 8, 96, 16, 16)
    assert TINY_VPM.feature_size == 16
    up0 = F.interpolate(outs[0], scale_factor=2, mode="bilinear")  # (B·F, 64, 16, 16)
    expect = torch.cat([up0, outs[1]], dim=1).reshape(2, 8, 96, 16, 16)
    assert torch.equal(feats, expect)
    # hooks are gone after the block, and they did not change the computation
    assert not tiny_vpm.unet._forward_hooks and not tiny_vpm.unet._forward_pre_hooks
    assert all(not b._forward_hooks for b in tiny_vpm.unet.up_blocks)
    with torch.no_grad():
        assert torch.equal(d_hooked, tiny_vpm(x, tiny_vpm.sigmas()[0], cond))


def test_first_sampler_step_serves_the_features(tiny_vpm, make_cond):
    """The features captured during hybrid_sample's first step equal a separate first-step extraction."""
    cond = make_cond(2, seed=1)
    x = tiny_vpm.initial_noise(2, torch.Generator().manual_seed(5), num_frames=3)
    sig = tiny_vpm.sigmas()[:4].clone()
    sig[-1] = 0.0  # a short schedule keeps the test fast; the first σ is the real one
    with torch.no_grad(), capture_features(tiny_vpm) as cap:
        out = hybrid_sample(tiny_vpm, x, sig, cond, stochastic_steps=1, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        ref = first_step(tiny_vpm, cond, x=x)
    assert len(cap.all_features) == 1  # only the first UNet call is kept
    assert torch.equal(cap.features, ref.features)
    assert torch.equal(out.first_denoised, ref.denoised)
    with torch.no_grad(), capture_features(tiny_vpm, first_only=False) as cap_all:
        hybrid_sample(tiny_vpm, x, sig, cond, stochastic_steps=1, generator=torch.Generator().manual_seed(0))
    assert len(cap_all.all_features) == 3


def test_capture_with_gradients(tiny_vpm, make_cond):
    x = torch.randn(1, 2, 4, 16, 16)
    with capture_features(tiny_vpm, detach=False) as cap:
        tiny_vpm(x, 5.0, make_cond(1))
    cap.features.sum().backward()
    assert tiny_vpm.unet.conv_in.weight.grad is not None
    tiny_vpm.zero_grad(set_to_none=True)


def test_two_cameras_concatenate_along_tokens(tiny_vpm, make_cond):
    cond = make_cond(3)
    gripper = torch.randn(3, 4, 16, 16)
    with torch.no_grad():
        tok = camera_tokens(tiny_vpm, [cond["first_latent"], gripper], cond["text"], torch.Generator().manual_seed(0))
    assert tok.shape == (3, 8, 2 * 16 * 16, 96)
    assert feature_tokens(torch.zeros(3, 8, 96, 16, 16)).shape == (3, 8, 256, 96)


@pytest.mark.parametrize("clips", [1, 4, 5])
def test_clips_per_call_gives_the_features_of_one_call(tiny_vpm, make_cond, clips):
    """The UNet on slices of the 6 clips (2 cameras × 3), from x_T drawn for all first: the same tokens, and the
    generator left where one call leaves it (the AGM's noise after it is unchanged)."""
    cond = make_cond(3)
    cams = [cond["first_latent"], torch.randn(3, 4, 16, 16)]
    g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    with torch.no_grad():
        one = camera_tokens(tiny_vpm, cams, cond["text"], g1, pool=4)
        sliced = camera_tokens(tiny_vpm, cams, cond["text"], g2, pool=4, clips_per_call=clips)
    torch.testing.assert_close(sliced, one, rtol=1e-5, atol=1e-5)
    assert torch.equal(torch.randn(4, generator=g1), torch.randn(4, generator=g2))


def test_pooled_tokens_are_cell_means(tiny_vpm, make_cond):
    """feature_pool p: token (cam, r, c) is the mean of the p × p cell at rows r·p…, columns c·p… of that map."""
    feats = torch.randn(2, 3, 5, 8, 8)
    pooled = pool_features(feats, 4)  # (2, 3, 5, 2, 2)
    assert pooled.shape == (2, 3, 5, 2, 2)
    torch.testing.assert_close(pooled[1, 2, :, 1, 0], feats[1, 2, :, 4:8, 0:4].mean(dim=(-2, -1)))
    assert pool_features(feats, 1) is feats
    with pytest.raises(ValueError, match="feature_pool 3 must be >= 1 and divide the 8×8 feature map"):
        pool_features(feats, 3)
    cond = make_cond(2)
    gripper = torch.randn(2, 4, 16, 16)
    with torch.no_grad():
        full = camera_tokens(tiny_vpm, [cond["first_latent"], gripper], cond["text"], torch.Generator().manual_seed(0))
        tok = camera_tokens(tiny_vpm, [cond["first_latent"], gripper], cond["text"], torch.Generator().manual_seed(0),
                            pool=4)  # fmt: skip
    assert tok.shape == (2, 8, 2 * 4 * 4, 96)
    # the gripper camera's cell (row 3, column 1) = mean over its 16 × 16 map's rows 12–15, columns 4–7
    grid = full[:, :, 256:].reshape(2, 8, 16, 16, 96)  # (B, F, h, w, C) of the second camera
    torch.testing.assert_close(tok[:, :, 16 + 3 * 4 + 1], grid[:, :, 12:16, 4:8].mean(dim=(2, 3)))


def test_no_capture_raises(tiny_vpm):
    with capture_features(tiny_vpm) as cap:
        pass
    with pytest.raises(RuntimeError, match="nothing was captured"):
        _ = cap.features


def test_svd_feature_shapes_on_meta():
    """VPP: up_blocks[0] (1280 × 8², upsampled ×2) ‖ up_blocks[1] (1280 × 16²) → (B, 16, 2560, 16, 16)."""
    with torch.device("meta"):
        vpm = VideoPredictionModel(build_unet(SVD_VPM.unet), SVD_VPM).to("meta")
    x = torch.empty(1, 16, 4, 32, 32, device="meta")
    cond = {"first_latent": torch.empty(1, 4, 32, 32, device="meta"), "text": torch.empty(1, 20, 512, device="meta")}
    with torch.no_grad(), capture_features(vpm) as cap:
        d = vpm(x, torch.full((1,), 700.0, device="meta"), cond)
    assert d.shape == (1, 16, 4, 32, 32)
    assert cap.features.shape == (1, 16, 2560, 16, 16) == (1, 16, SVD_VPM.feature_dim, 16, 16)
    assert feature_tokens(cap.features).shape == (1, 16, 256, 2560)


def test_feature_extraction_stops_after_the_last_captured_block(tiny_vpm, make_cond):
    """VPP's step_unet: the up path ends after up_blocks[1]; the captured tensors equal a full forward's."""
    cond = make_cond(2)
    x = tiny_vpm.initial_noise(2, torch.Generator().manual_seed(3))
    calls: list[str] = []
    unet = tiny_vpm.unet
    named = [(f"up{i}", b) for i, b in enumerate(unet.up_blocks)] + [("conv_out", unet.conv_out)]
    hs = [m.register_forward_hook(lambda *_, n=n: calls.append(n)) for n, m in named]
    try:
        with torch.no_grad():
            early = first_step(tiny_vpm, cond, x=x, features_only=True)
            assert calls == ["up0", "up1"] and early.denoised is None  # up_blocks[2] and conv_out never ran
            calls.clear()
            full = first_step(tiny_vpm, cond, x=x)
            assert calls == ["up0", "up1", "up2", "conv_out"]
    finally:
        for h in hs:
            h.remove()
    assert torch.equal(early.features, full.features)
    with torch.no_grad():
        tokens = camera_tokens(tiny_vpm, [cond["first_latent"]], cond["text"], torch.Generator().manual_seed(0))
    assert tokens.shape == (2, 8, 256, 96)
    assert not unet._forward_hooks and all(not b._forward_hooks for b in unet.up_blocks)


def test_vpp_upsamples_by_nearest(make_cond):
    """The svd preset (VPP) brings up_blocks[0] to 16² by nearest neighbour, the tiny preset by bilinear."""
    from dataclasses import replace

    assert SVD_VPM.cond.feature_resize == "nearest" and TINY_VPM.cond.feature_resize == "bilinear"
    torch.manual_seed(0)
    cfg = replace(TINY_VPM, cond=replace(TINY_VPM.cond, feature_resize="nearest"))
    vpm = VideoPredictionModel.from_config(cfg, with_vae=False).eval()
    outs = {}
    h = vpm.unet.up_blocks[0].register_forward_hook(lambda m, a, o: outs.__setitem__(0, o))
    with torch.no_grad():
        f = first_step(vpm, make_cond(1), torch.Generator().manual_seed(0), features_only=True).features
    h.remove()
    up0 = outs[0].repeat_interleave(2, dim=-1).repeat_interleave(2, dim=-2)  # (F, 64, 16, 16), each value 2 × 2
    assert torch.equal(f[0, :, :64], up0)
