"""Text encoders (MiniLM embedding, local CLIP) and the VideoActionPolicy: batched actions, save/load."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from vampo.models import CLIPText, SentenceEmbeddingText, VideoActionPolicy, VideoPredictionModel
from vampo.models.presets import (
    TINY_POLICY,
    TINY_POOLED_POLICY,
    AGMConfig,
    ConditioningConfig,
    PolicyConfig,
    UNetConfig,
    VPMConfig,
)


def _obs(n=3, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "rgb_static": rng.integers(0, 256, (n, 200, 200, 3), dtype=np.uint8),
        "rgb_gripper": rng.integers(0, 256, (n, 84, 84, 3), dtype=np.uint8),
        "robot_obs": rng.standard_normal((n, 15)),
    }


def _tiny_clip_dir(path):
    """A CLIP text model + tokenizer small enough to build in a test, saved in the transformers layout."""
    from transformers import CLIPTextConfig, CLIPTextModelWithProjection, CLIPTokenizer

    letters = [chr(c) for c in range(ord("a"), ord("z") + 1)]
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for t in letters + [c + "</w>" for c in letters]:
        vocab[t] = len(vocab)
    path.mkdir(parents=True)
    (path / "vocab.json").write_text(json.dumps(vocab))
    (path / "merges.txt").write_text("#version: 0.2\n")
    CLIPTokenizer(str(path / "vocab.json"), str(path / "merges.txt")).save_pretrained(str(path))
    cfg = CLIPTextConfig(
        vocab_size=len(vocab),
        hidden_size=32,
        intermediate_size=37,
        num_hidden_layers=2,
        num_attention_heads=4,
        max_position_embeddings=32,
        projection_dim=16,
        bos_token_id=0,
        eos_token_id=1,
        pad_token_id=1,
    )
    torch.manual_seed(0)
    CLIPTextModelWithProjection(cfg).save_pretrained(str(path))


def test_minilm_tokens_and_goal():
    enc = SentenceEmbeddingText()
    e = torch.randn(5, 384)
    tokens, goal = enc(e)
    assert tokens.shape == (5, 1, 384) and torch.equal(tokens[:, 0], e) and torch.equal(goal, e)
    with pytest.raises(ValueError, match="384"):
        enc(torch.randn(5, 512))


def test_clip_from_local_path_feeds_the_vpm(tmp_path):
    _tiny_clip_dir(tmp_path / "clip")
    enc = CLIPText.from_pretrained(tmp_path / "clip", max_length=20)
    tokens, goal = enc(["open the drawer", "push the block"])
    assert tokens.shape == (2, 20, 32) and goal.shape == (2, 16)
    again, _ = CLIPText.from_pretrained(tmp_path / "clip")(["open the drawer", "push the block"])
    assert torch.equal(tokens, again)
    cfg = VPMConfig(
        unet=UNetConfig(cross_attention_dim=64),
        cond=ConditioningConfig(text_encoder="clip", text_dim=32, text_tokens=20, text_repeat=2),
    )
    vpm = VideoPredictionModel.from_config(cfg, with_vae=False)
    with torch.no_grad():
        d = vpm(torch.randn(2, 2, 4, 16, 16), 2.0, {"first_latent": torch.randn(2, 4, 16, 16), "text": tokens})
    assert d.shape == (2, 2, 4, 16, 16)
    with pytest.raises(FileNotFoundError, match="config.json"):
        CLIPText.from_pretrained(tmp_path / "missing")


@pytest.mark.slow
def test_minilm_embeds_strings_offline():
    e = SentenceEmbeddingText.embed_strings(["open the drawer", "open the drawer", "turn on the light"])
    assert e.shape == (3, 384) and torch.allclose(e[0], e[1]) and torch.allclose(e.norm(dim=1), torch.ones(3))


def test_predict_actions_batched(tiny_policy):
    lang = np.random.default_rng(0).standard_normal((3, 384)).astype(np.float32)
    a = tiny_policy.predict_actions(_obs(3), lang, torch.Generator().manual_seed(0))
    b = tiny_policy.predict_actions(_obs(3), lang, torch.Generator().manual_seed(0))
    assert a.shape == (3, 10, 7) and torch.equal(a, b)
    assert a.abs().max() <= 1 and set(a[..., -1].unique().tolist()) <= {-1.0, 1.0}
    with pytest.raises(ValueError, match="rgb_gripper"):
        tiny_policy.predict_actions({k: v for k, v in _obs(3).items() if k != "rgb_gripper"}, lang)
    with pytest.raises(ValueError, match="robot_obs"):  # the tiny head reads proprioception
        tiny_policy.predict_actions({k: v for k, v in _obs(3).items() if k != "robot_obs"}, lang)


def test_policy_loss_backward_reaches_only_the_heads(tiny_policy):
    first = [torch.randn(2, 4, 16, 16), torch.randn(2, 4, 16, 16)]
    tokens, goal = tiny_policy.text(torch.randn(2, 384))
    loss = tiny_policy.loss(first, tokens, goal, torch.rand(2, 10, 7) * 2 - 1, torch.Generator().manual_seed(0),
                            proprio=torch.randn(2, 15))  # fmt: skip
    loss.backward()
    assert all(p.grad is not None for p in tiny_policy.trainable_parameters())
    assert all(p.grad is None for p in tiny_policy.vpm.unet.parameters())
    tiny_policy.zero_grad(set_to_none=True)


def test_policy_save_load_bit_identical(tmp_path, tiny_policy):
    tiny_policy.agm.set_proprio_stats(torch.randn(50, 15) * 3 + 1)  # the standardisation is saved with the weights
    tiny_policy.save_pretrained(tmp_path / "policy")
    back = VideoActionPolicy.from_pretrained(tmp_path / "policy", expected=TINY_POLICY)
    lang = torch.randn(2, 384)
    a = tiny_policy.predict_actions(_obs(2), lang, torch.Generator().manual_seed(4))
    b = back.predict_actions(_obs(2), lang, torch.Generator().manual_seed(4))
    assert torch.equal(a, b)
    wrong = PolicyConfig(video_former=TINY_POLICY.video_former, agm=AGMConfig(num_obs_tokens=32, heads=2))
    with pytest.raises(ValueError, match="agm.heads: expected 2, found 4"):
        VideoActionPolicy.from_pretrained(tmp_path / "policy", expected=wrong)
    (tmp_path / "policy" / "agm" / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="agm/model.safetensors"):
        VideoActionPolicy.from_pretrained(tmp_path / "policy")


def test_inconsistent_policy_config_names_fields(tiny_vpm):
    bad = PolicyConfig(video_former=TINY_POLICY.video_former, agm=AGMConfig(num_obs_tokens=7, dim=32))
    with pytest.raises(ValueError) as e:
        VideoActionPolicy(tiny_vpm, bad)
    assert "agm.dim" in str(e.value) and "agm.num_obs_tokens" in str(e.value)
    unpooled = replace(TINY_POOLED_POLICY, feature_pool=1)  # its 32 position embeddings are for 4 × 4 pooled maps
    with pytest.raises(ValueError, match="video_former.num_tokens 32 != cameras × pooled map = 512 feature tokens"):
        VideoActionPolicy(tiny_vpm, unpooled)
    with pytest.raises(ValueError, match="feature_pool 3 does not divide the VPM's 16×16 feature map"):
        VideoActionPolicy(tiny_vpm, replace(TINY_POLICY, feature_pool=3))


def test_pooled_policy_acts_and_round_trips(tmp_path, tiny_vpm):
    """`tiny_pooled`: 2 cameras × 4 × 4 cells = 32 tokens per frame; feature_pool survives save/load."""
    policy = VideoActionPolicy(tiny_vpm, TINY_POOLED_POLICY).eval()
    tokens, _ = policy.text(torch.randn(2, 384))
    feats = policy.features([torch.randn(2, 4, 16, 16)] * 2, tokens, torch.Generator().manual_seed(0))
    assert feats.shape == (2, 8, 32, 96)
    policy.save_pretrained(tmp_path / "policy")
    back = VideoActionPolicy.from_pretrained(tmp_path / "policy", expected=TINY_POOLED_POLICY)
    assert back.cfg.feature_pool == 4
    lang = torch.randn(2, 384)
    a = policy.predict_actions(_obs(2), lang, torch.Generator().manual_seed(1))
    assert a.shape == (2, 10, 7)
    assert torch.equal(a, back.predict_actions(_obs(2), lang, torch.Generator().manual_seed(1)))
    with pytest.raises(ValueError, match="feature_pool: expected 1, found 4"):
        VideoActionPolicy.from_pretrained(tmp_path / "policy", expected=TINY_POLICY)


def test_coarse_policy_reads_two_by_two_cells(tmp_path, tiny_vpm):
    """`tiny_coarse`: 2 cameras × 2 × 2 cells = 8 tokens per frame, each the mean of an 8 × 8 block of the map."""
    from vampo.models.presets import TINY_COARSE_POLICY, policy_preset

    assert policy_preset("tiny_coarse") is TINY_COARSE_POLICY
    policy = VideoActionPolicy(tiny_vpm, TINY_COARSE_POLICY).eval()
    fine = VideoActionPolicy(tiny_vpm, replace(TINY_COARSE_POLICY, feature_pool=1,
                             video_former=replace(TINY_COARSE_POLICY.video_former, num_tokens=512))).eval()  # fmt: skip
    tokens, _ = policy.text(torch.randn(2, 384))
    first = [torch.randn(2, 4, 16, 16)] * 2
    feats = policy.features(first, tokens, torch.Generator().manual_seed(0))
    full = fine.features(first, tokens, torch.Generator().manual_seed(0))  # (2, 8, 2·16·16, 96), the same x_T
    assert feats.shape == (2, 8, 8, 96)
    block = full[:, :, 256:].reshape(2, 8, 16, 16, 96)[:, :, 8:, :8].mean((2, 3))  # gripper camera, lower-left cell
    torch.testing.assert_close(feats[:, :, 4 + 2], block, rtol=1e-5, atol=1e-5)
    policy.save_pretrained(tmp_path / "policy")
    back = VideoActionPolicy.from_pretrained(tmp_path / "policy", expected=TINY_COARSE_POLICY)
    lang = torch.randn(2, 384)
    a = policy.predict_actions(_obs(2), lang, torch.Generator().manual_seed(1))
    assert torch.equal(a, back.predict_actions(_obs(2), lang, torch.Generator().manual_seed(1)))
