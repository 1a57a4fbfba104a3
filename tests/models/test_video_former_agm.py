"""Video Former and AGM: shapes (tiny and vpp on meta), forward/backward, EDM σ_data 0.5, 10-step sampling."""

from __future__ import annotations

import pytest
import torch

from vampo.models import ActionGenerationModel, VideoFormer
from vampo.models.presets import TINY_POLICY, VPP_POLICY, AGMConfig, VideoFormerConfig


def test_video_former_tiny_forward_backward():
    vf = VideoFormer(TINY_POLICY.video_former)
    tok = torch.randn(2, 8, 512, 96, requires_grad=True)
    out = vf(tok)
    assert out.shape == (2, 8 * 4, 64)
    out.square().mean().backward()
    assert tok.grad is not None and all(p.grad is not None for p in vf.parameters())
    with pytest.raises(ValueError, match="time embedding for 8 frames"):
        vf(torch.randn(1, 9, 4, 96))
    with pytest.raises(ValueError, match="96"):
        vf(torch.randn(1, 8, 4, 95))


def test_video_former_temporal_mixing_is_real():
    """Changing frame 0 changes the tokens of other frames (temporal attention), not only its own."""
    torch.manual_seed(0)
    vf = VideoFormer(VideoFormerConfig(input_dim=8, num_frames=3)).eval()
    a = torch.randn(1, 3, 5, 8)
    b = a.clone()
    b[:, 0] += 1
    with torch.no_grad():
        oa, ob = vf(a).view(1, 3, 4, 64), vf(b).view(1, 3, 4, 64)
    assert not torch.allclose(oa[:, 2], ob[:, 2])


def test_token_position_embedding_makes_the_former_see_where_a_feature_is():
    """Without it the perceiver's cross-attention is a set function of a frame's tokens: permuting them leaves
    the output unchanged; with `num_tokens` the same features at other positions give other tokens."""
    torch.manual_seed(0)
    a = torch.randn(1, 3, 5, 8)
    perm = a[:, :, torch.tensor([4, 2, 0, 1, 3])]  # the same features, at other positions
    plain = VideoFormer(VideoFormerConfig(input_dim=8, num_frames=3)).eval()
    placed = VideoFormer(VideoFormerConfig(input_dim=8, num_frames=3, num_tokens=5)).eval()
    with torch.no_grad():
        torch.testing.assert_close(plain(a), plain(perm))
        assert not torch.allclose(placed(a), placed(perm), atol=1e-4)
    assert placed.token_pos_emb.std() > 0  # initialised like the other embeddings (init_weights), not zeros
    with pytest.raises(ValueError, match="position embeddings for 5 tokens, got 4"):
        placed(torch.randn(1, 3, 4, 8))


def test_vpp_shapes_on_meta():
    with torch.device("meta"):
        vf = VideoFormer(VPP_POLICY.video_former)
        agm = ActionGenerationModel(VPP_POLICY.agm)
    tokens = vf(torch.empty(1, 16, 512, 2560, device="meta"))
    assert tokens.shape == (1, 224, 384)  # paper: 16 × 14 × 384 tokens
    ctx = agm.net.encode({"tokens": tokens, "goal": torch.empty(1, 512, device="meta")})
    assert ctx.shape == (1, 225, 384)  # paper: condition 225 × 384
    out = agm(torch.empty(1, 10, 7, device="meta"), torch.ones(1, device="meta"), {"context": ctx})
    assert out.shape == (1, 10, 7)
    c = VPP_POLICY.agm
    assert (c.dim, c.heads, c.encoder_layers, c.decoder_layers, c.num_steps, c.chunk) == (384, 8, 4, 4, 10, 10)
    v = VPP_POLICY.video_former
    assert (v.input_dim, v.latent_dim, v.heads, v.depth, v.num_latents, v.dim) == (2560, 512, 8, 6, 14, 384)


def _agm_cond(b=2, cfg=TINY_POLICY.agm, seed=0):
    g = torch.Generator().manual_seed(seed)
    cond = {
        "tokens": torch.randn(b, cfg.num_obs_tokens, cfg.dim, generator=g),
        "goal": torch.randn(b, cfg.goal_dim, generator=g),
    }
    if cfg.proprio_dim:
        cond["proprio"] = torch.randn(b, cfg.proprio_dim, generator=g)
    return cond


def test_agm_forward_backward_and_edm_scaling():
    torch.manual_seed(0)
    agm = ActionGenerationModel(TINY_POLICY.agm)
    assert agm.pre.prediction == "edm" and agm.pre.sigma_data == 0.5
    a = torch.rand(2, 10, 7) * 2 - 1
    loss = agm.loss(a, _agm_cond(), torch.Generator().manual_seed(0))
    loss.backward()
    assert all(p.grad is not None for p in agm.parameters())
    # EDM Table 1 with σ_d = 0.5: D = σ_d²/(σ²+σ_d²)·a + σσ_d/√(σ²+σ_d²)·F(a/√(σ²+σ_d²))
    sigma = torch.tensor([0.1, 3.0])
    cond = _agm_cond()
    with torch.no_grad():
        s = sigma.view(2, 1, 1)
        f = agm.net(a / (s**2 + 0.25).sqrt(), 0.25 * sigma.log(), cond)
        expect = 0.25 / (s**2 + 0.25) * a + s * 0.5 / (s**2 + 0.25).sqrt() * f
        assert torch.allclose(agm(a, sigma, cond), expect, atol=1e-6)


def test_agm_sampling_is_10_deterministic_steps():
    torch.manual_seed(0)
    agm = ActionGenerationModel(AGMConfig(num_obs_tokens=3)).eval()
    calls = []
    h = agm.net.register_forward_pre_hook(lambda m, a: calls.append(a[1].clone()))
    cond = _agm_cond(4, AGMConfig(num_obs_tokens=3))
    a = agm.sample(cond, torch.Generator().manual_seed(1))
    h.remove()
    b = agm.sample(cond, torch.Generator().manual_seed(1))
    assert a.shape == (4, 10, 7) and torch.equal(a, b) and a.abs().max() <= 1
    assert len(calls) == 10
    assert torch.allclose(torch.stack(calls)[:, 0], 0.25 * agm.sigmas()[:-1].log())


def test_agm_cond_errors_name_the_key():
    agm = ActionGenerationModel(TINY_POLICY.agm)
    with pytest.raises(ValueError, match="'goal'"):
        agm(torch.zeros(1, 10, 7), 1.0, {"tokens": torch.zeros(1, 32, 64)})
    with pytest.raises(ValueError, match="tokens"):
        agm(torch.zeros(1, 10, 7), 1.0, {"tokens": torch.zeros(1, 31, 64), "goal": torch.zeros(1, 384)})
    with pytest.raises(ValueError, match="'proprio'"):
        agm(torch.zeros(1, 10, 7), 1.0, {"tokens": torch.zeros(1, 32, 64), "goal": torch.zeros(1, 384)})
    with pytest.raises(ValueError, match=r"proprio.*\(1, 15\)"):
        agm(torch.zeros(1, 10, 7), 1.0, {"tokens": torch.zeros(1, 32, 64), "goal": torch.zeros(1, 384),
                                         "proprio": torch.zeros(1, 7)})  # fmt: skip


def test_proprio_is_standardised_by_the_stored_statistics():
    torch.manual_seed(0)
    agm = ActionGenerationModel(TINY_POLICY.agm).eval()
    robot = torch.randn(200, 15, dtype=torch.float64) * torch.linspace(0.1, 5, 15) + 3
    robot[:, 3] = 0.0  # a constant dimension (MetaWorld's euler) gets the floor std, not a division by 0
    agm.set_proprio_stats(robot)
    torch.testing.assert_close(agm.net.proprio_mean, robot.mean(0).float())
    assert agm.net.proprio_std[3] == pytest.approx(1e-2) and agm.net.proprio_std[14] > 4
    cond = _agm_cond(2)
    z = agm.net._proprio(cond, 2)
    torch.testing.assert_close(z, (cond["proprio"] - agm.net.proprio_mean) / agm.net.proprio_std)
    # The proprioception token changes the context (and so the actions).
    ctx = agm.net.encode(cond)
    assert ctx.shape == (2, 1 + 1 + TINY_POLICY.agm.num_obs_tokens, TINY_POLICY.agm.dim)
    assert not torch.allclose(ctx, agm.net.encode({**cond, "proprio": cond["proprio"] + 1}))
    no_proprio = ActionGenerationModel(AGMConfig(num_obs_tokens=32))  # VPP's head: vision and language only
    assert not hasattr(no_proprio.net, "proprio_proj") and "proprio_mean" not in no_proprio.state_dict()
