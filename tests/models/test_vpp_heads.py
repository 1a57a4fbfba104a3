"""VPP's heads (Video Former, GCDenoiser network, CLIP text tower) against plain re-derivations of VPP's code.

Each `ref_*` below follows VPP's module code step by step (policy_models/module/Video_Former.py,
edm_diffusion/score_wrappers.py, module/diffusion_decoder.py, module/transformers/transformer_blocks.py,
module/clip.py) in torch.nn.functional ops on a state dict with VPP's key names — written from the VPP code,
not from ours — so a wrong quirk in either shows up as a mismatch. The `quirk` switches flip one of VPP's
peculiarities so that the tests can also show the comparison fails when the function differs.
"""

from __future__ import annotations

import re
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor

from vampo.diffusion import EDMDenoiser, Preconditioning
from vampo.models.presets import VPP_POLICY, AGMConfig, VideoFormerConfig
from vampo.models.vpp import (
    UNUSED_CLIP_PREFIXES,
    UNUSED_VPP_KEYS,
    OpenAICLIPText,
    VPPDiffusionTransformer,
    VPPVideoFormer,
    tokenize,
)
from vpp_reference import (
    CLIP_FP16,
    TOL,
    _tiny_bpe_tokenizer,
    clip_text_shapes,
    random_state,
    ref_encode_text,
    ref_gc_denoiser_forward,
    ref_inner_model,
    ref_video_former,
    rel_err_per_sample,
    vpp_inner_model_shapes,
    vpp_video_former_shapes,
)

# ------------------------------------------------------------------------------------------- Video Former


def _video_former_case(cfg: VideoFormerConfig, batch: int, length: int, seed: int, dtype=torch.float32):
    dim_head = cfg.latent_dim // cfg.heads
    shapes = vpp_video_former_shapes(
        cfg.input_dim, cfg.dim, cfg.depth, cfg.heads, dim_head, cfg.num_frames, cfg.num_latents
    )
    state = random_state(shapes, seed, dtype)
    model = VPPVideoFormer(cfg).to(dtype).eval()
    assert set(model.state_dict()) == set(shapes)  # VPP's keys one for one, nothing extra
    model.load_state_dict(state, strict=True)
    g = torch.Generator().manual_seed(seed + 1)
    x = torch.randn(batch, cfg.num_frames, length, cfg.input_dim, generator=g, dtype=dtype)
    with torch.no_grad():
        ours = model(x)
        ref = ref_video_former(state, x, cfg.depth, cfg.heads, dim_head)
    assert ours.shape == (batch, cfg.num_frames * cfg.num_latents, cfg.dim)
    return rel_err_per_sample(ours, ref)


TINY_VF = VideoFormerConfig(
    arch="vpp", input_dim=24, mlp_hidden_dim=32, dim=16, num_latents=3, num_frames=4, heads=2, latent_dim=16, depth=2
)


def test_video_former_tiny_matches_vpp():
    errs = _video_former_case(TINY_VF, batch=3, length=5, seed=0)
    assert max(errs) <= TOL, errs
    # In float64 the two agree to roundoff: the same function, not merely a close one.
    errs64 = _video_former_case(TINY_VF, batch=3, length=5, seed=0, dtype=torch.float64)
    assert max(errs64) <= 1e-12, errs64


def test_video_former_vpp_widths_short_input_matches_vpp():
    errs = _video_former_case(VPP_POLICY.video_former, batch=2, length=8, seed=1)
    assert max(errs) <= TOL, errs


@pytest.mark.slow
def test_video_former_vpp_widths_full_input_matches_vpp():
    # x (2, 16, 512, 2560): two cameras × 16 × 16 feature tokens of 2560 channels, as VPP feeds it.
    errs = _video_former_case(VPP_POLICY.video_former, batch=2, length=512, seed=2)
    assert max(errs) <= TOL, errs


def test_video_former_time_embedding_goes_on_features_only():
    # VPP adds time_pos_emb[t] to the embedded features of frame t, not to the latents. So shifting every
    # frame's embedding by one vector u is the same function as shifting goal_emb's output bias by u; were the
    # embedding also added to the latents, the two would differ.
    model = VPPVideoFormer(TINY_VF).eval()
    twin = VPPVideoFormer(TINY_VF).eval()
    twin.load_state_dict(model.state_dict())
    x, u = torch.randn(2, 4, 5, 24), torch.randn(16)
    with torch.no_grad():
        base = model(x)
        model.time_pos_emb.add_(u)
        twin.goal_emb[2].bias.add_(u)
        moved, twin_out = model(x), twin(x)
    assert not torch.allclose(base, moved, atol=1e-3)
    assert torch.allclose(twin_out, moved, atol=1e-5)


def test_video_former_rejects_wrong_shapes():
    model = VPPVideoFormer(TINY_VF)
    with pytest.raises(ValueError, match=r"\(B, T=4, L, C=24\)"):
        model(torch.randn(2, 3, 5, 24))  # VPP's temporal mask fixes T
    with pytest.raises(ValueError, match=r"C=24"):
        model(torch.randn(2, 4, 5, 23))
    with pytest.raises(ValueError, match=r"\(B, T=4"):
        model(torch.randn(4, 5, 24))
    with pytest.raises(ValueError, match="num_tokens"):
        VPPVideoFormer(replace(TINY_VF, num_tokens=8))


# -------------------------------------------------------------------------------- GCDenoiser / AGM network


def _agm_setup(cfg: AGMConfig, batch: int, seed: int):
    shapes = vpp_inner_model_shapes(cfg)
    state = random_state(shapes, seed)
    net = VPPDiffusionTransformer(cfg).eval()
    kept = {k: v for k, v in state.items() if not k.startswith(UNUSED_VPP_KEYS)}
    net.load_state_dict(kept, strict=True)
    g = torch.Generator().manual_seed(seed + 1)
    tokens = torch.randn(batch, cfg.num_obs_tokens, cfg.dim, generator=g)
    actions = torch.randn(batch, cfg.chunk, cfg.action_dim, generator=g)
    goal = torch.randn(batch, 1, cfg.goal_dim, generator=g)
    return state, net, tokens, actions, goal


VPP_AGM = VPP_POLICY.agm
SIGMAS = torch.tensor([0.001, 0.03, 1.0, 80.0])


def test_agm_keys_are_vpp_keys_minus_the_unused():
    shapes = vpp_inner_model_shapes(VPP_AGM)
    own = VPPDiffusionTransformer(VPP_AGM).state_dict()
    left_over = set(shapes) - set(own)
    assert set(own) <= set(shapes) and all(own[k].shape == shapes[k] for k in own)
    assert left_over == {k for k in shapes if k.startswith(UNUSED_VPP_KEYS)}
    mlps = [f"{m}.{i}.{w}" for m in ("goal_emb", "proprio_emb") for i in (0, 2) for w in ("weight", "bias")]
    assert left_over == {"pos_emb", *mlps}


def test_agm_matches_gc_denoiser_at_vpp_widths():
    state, net, tokens, actions, goal = _agm_setup(VPP_AGM, batch=4, seed=3)
    denoiser = EDMDenoiser(net, Preconditioning("edm", sigma_data=0.5))
    with torch.no_grad():
        ours = denoiser(actions, SIGMAS, {"tokens": tokens, "goal": goal})
        ref = ref_gc_denoiser_forward(state, tokens, actions, goal, SIGMAS, VPP_AGM.heads)
        # The raw network too: at σ = 0.001 the denoiser output is almost all skip connection.
        c_in = (1 / (SIGMAS**2 + 0.25).sqrt())[:, None, None]
        f_ours = net(actions * c_in, 0.25 * SIGMAS.log(), {"tokens": tokens, "goal": goal[:, 0]})
        f_ref = ref_inner_model(state, tokens, actions * c_in, goal, SIGMAS, VPP_AGM.heads)
    errs, f_errs = rel_err_per_sample(ours, ref), rel_err_per_sample(f_ours, f_ref)
    assert max(errs) <= TOL and max(f_errs) <= TOL, (errs, f_errs)


def test_agm_encode_once_then_context_is_the_same_function():
    _, net, tokens, actions, goal = _agm_setup(VPP_AGM, batch=2, seed=4)
    c_noise = torch.tensor([-1.0, 0.5])
    with torch.no_grad():
        direct = net(actions, c_noise, {"tokens": tokens, "goal": goal})
        ctx = net.encode({"tokens": tokens, "goal": goal})
        cached = net(actions, c_noise, {"context": ctx})
    assert ctx.shape == (2, 1 + VPP_AGM.num_obs_tokens, VPP_AGM.dim)
    assert torch.equal(direct, cached)


def test_agm_negative_checks_flipped_quirks_disagree():
    state, net, tokens, actions, goal = _agm_setup(VPP_AGM, batch=4, seed=5)
    denoiser = EDMDenoiser(net, Preconditioning("edm", sigma_data=0.5))
    sig = torch.full((4,), 1.0)  # σ = σ-scale: c_out ≈ 0.45, the network's share is large
    with torch.no_grad():
        ours = denoiser(actions, sig, {"tokens": tokens, "goal": goal})
        for quirk in ({"adaln": "dit"}, {"cross_mask": "none"}, {"cross_mask": "bottom_right"}):
            wrong = ref_gc_denoiser_forward(state, tokens, actions, goal, sig, VPP_AGM.heads, quirk=quirk)
            assert min(rel_err_per_sample(ours, wrong)) > 1e-2, quirk


def test_agm_cross_attention_is_causal_from_the_top_left():
    cfg = VPP_AGM
    _, net, tokens, actions, goal = _agm_setup(cfg, batch=2, seed=6)
    c_noise = torch.tensor([0.0, -0.5])
    with torch.no_grad():
        ctx = net.encode({"tokens": tokens, "goal": goal})
        base = net(actions, c_noise, {"context": ctx})
        for j in (0, 1, 4, cfg.chunk - 1, cfg.chunk, 100, ctx.shape[1] - 1):
            moved_ctx = ctx.clone()
            moved_ctx[:, j] += 3 * torch.randn(ctx.shape[0], ctx.shape[2])
            moved = net(actions, c_noise, {"context": moved_ctx})
            changed = (moved - base).abs().amax(dim=(0, 2)) > 1e-6  # per action position i
            # Action i sees context[0..i] (goal token, then the first i Video Former tokens); the decoder's
            # causal self-attention passes that on to later positions only.
            assert changed.tolist() == [i >= j for i in range(cfg.chunk)], (j, changed.tolist())


def test_agm_adaln_is_shift_plus_x_times_scale():
    _, net, tokens, actions, goal = _agm_setup(VPP_AGM, batch=2, seed=7)
    blk = net.decoder.blocks[0]
    seen = {}
    blk.register_forward_pre_hook(lambda m, args: seen.update(x=args[0]))
    blk.attn.register_forward_pre_hook(lambda m, args: seen.update(attn_in=args[0]))
    c_noise = torch.tensor([0.3, -2.0])
    with torch.no_grad():
        net(actions, c_noise, {"tokens": tokens, "goal": goal})
        c = net.sigma_emb(c_noise[:, None])
        shift, scale = blk.adaLN_zero(c)[:2]
        normed = F.layer_norm(seen["x"], (VPP_AGM.dim,), blk.ln_1.weight, None, 1e-5)
    assert torch.allclose(seen["attn_in"], shift + normed * scale, atol=1e-5)
    assert not torch.allclose(seen["attn_in"], shift + normed * (1 + scale), atol=1e-2)


def test_agm_dropout_only_in_train_mode():
    state, net, tokens, actions, goal = _agm_setup(VPP_AGM, batch=2, seed=8)
    cond = {"tokens": tokens, "goal": goal}
    c_noise = torch.tensor([0.0, 1.0])
    with torch.no_grad():
        net.eval()
        e1, e2 = net(actions, c_noise, cond), net(actions, c_noise, cond)
        net.train()
        t1, t2 = net(actions, c_noise, cond), net(actions, c_noise, cond)
        net.eval()
    assert torch.equal(e1, e2) and not torch.allclose(t1, t2)
    assert not torch.allclose(t1, e1)
    # The same weights with VPP's rates at 0 are deterministic in train mode too.
    quiet = VPPDiffusionTransformer(replace(VPP_AGM, attn_dropout=0.0, resid_dropout=0.0, mlp_dropout=0.0)).train()
    quiet.load_state_dict(net.state_dict())
    with torch.no_grad():
        assert torch.allclose(quiet(actions, c_noise, cond), e1, atol=1e-5)


def _ref_without_branches(state, tokens, actions_in, goal, sigma, heads, drop: str):
    """ref_inner_model with every attention ('attn') or every MLP ('mlp') residual branch removed."""

    def removed(key: str) -> bool:  # the last (bias-free) projection of a removed branch
        if drop == "attn":
            return key.endswith((".attn.c_proj.weight", ".cross_att.c_proj.weight"))
        return key.endswith(".mlp.c_proj.weight")

    cut = {k: torch.zeros_like(v) if removed(k) else v for k, v in state.items()}
    return ref_inner_model(cut, tokens, actions_in, goal, sigma, heads)


@pytest.mark.parametrize(
    "rates, drop",
    [((0.0, 1.0, 0.0), "attn"), ((1.0, 0.0, 0.0), "attn"), ((0.0, 0.0, 1.0), "mlp")],
    ids=["resid_dropout_on_attention_branches", "attn_dropout_on_attention_probs", "mlp_dropout_on_mlp_branches"],
)
def test_agm_dropouts_act_where_vpp_applies_them(rates, drop):
    # At rate 1 a dropout zeroes what it acts on: the attention probabilities (attn_dropout) or the attention
    # outputs (resid_dropout) zero every attention branch — encoder self, decoder self and cross — and
    # mlp_dropout every MLP branch; nothing else (embeddings, adaLN, σ MLP) may be touched.
    cfg = replace(VPP_AGM, attn_dropout=rates[0], resid_dropout=rates[1], mlp_dropout=rates[2])
    state, _, tokens, actions, goal = _agm_setup(VPP_AGM, batch=2, seed=9)
    net = VPPDiffusionTransformer(cfg)
    net.load_state_dict({k: v for k, v in state.items() if not k.startswith(UNUSED_VPP_KEYS)})
    sigma = torch.tensor([0.5, 2.0])
    with torch.no_grad():
        ours = net.train()(actions, 0.25 * sigma.log(), {"tokens": tokens, "goal": goal})
        ref = _ref_without_branches(state, tokens, actions, goal, sigma, cfg.heads, drop)
    assert max(rel_err_per_sample(ours, ref)) <= TOL


def test_agm_rejects_wrong_inputs():
    _, net, tokens, actions, goal = _agm_setup(VPP_AGM, batch=2, seed=10)
    c = torch.zeros(2)
    with pytest.raises(ValueError, match=r"\(B, 224, 384\)"):
        net(actions, c, {"tokens": tokens[:, :10], "goal": goal})
    with pytest.raises(ValueError, match=r"\(B, 1, 512\)"):
        net(actions, c, {"tokens": tokens, "goal": goal.expand(2, 3, 512)})
    with pytest.raises(ValueError, match="missing key 'goal'"):
        net(actions, c, {"tokens": tokens})
    with pytest.raises(ValueError, match=r"\(B, 10, 7\)"):
        net(actions[:, :5], c, {"tokens": tokens, "goal": goal})
    with pytest.raises(ValueError, match="proprio_dim"):
        VPPDiffusionTransformer(replace(VPP_AGM, proprio_dim=15))


# ---------------------------------------------------------------------------------------------- CLIP text


TINY_CLIP = {"vocab": 40, "ctx": 16, "width": 128, "layers": 2, "embed": 32}


def _tiny_clip_state(seed: int = 0) -> dict[str, Tensor]:
    state = random_state(clip_text_shapes(**TINY_CLIP), seed)
    g = torch.Generator().manual_seed(seed)
    state["token_embedding.weight"] = 0.5 * torch.randn(TINY_CLIP["vocab"], TINY_CLIP["width"], generator=g)
    state["positional_embedding"] = 0.1 * torch.randn(TINY_CLIP["ctx"], TINY_CLIP["width"], generator=g)
    # Not text tower: a full CLIP state dict also holds these, which the loader must skip.
    state["visual.proj"] = torch.randn(64, TINY_CLIP["embed"], generator=g)
    state["visual.conv1.weight"] = torch.randn(64, 3, 4, 4, generator=g)
    state["logit_scale"] = torch.tensor(4.6)
    state["input_resolution"] = torch.tensor(224)
    return state


def _tiny_ids(batch: int, seed: int) -> Tensor:
    g = torch.Generator().manual_seed(seed)
    sot, eot = TINY_CLIP["vocab"] - 2, TINY_CLIP["vocab"] - 1  # as in CLIP: SOT and EOT are the two largest ids
    ids = torch.zeros(batch, TINY_CLIP["ctx"], dtype=torch.long)
    for b in range(batch):
        n = 2 + b * 3  # different EOT positions, the last row nearly full
        ids[b, 0] = sot
        ids[b, 1 : 1 + n] = torch.randint(1, sot, (n,), generator=g)
        ids[b, 1 + n] = eot
    return ids


def test_clip_text_matches_openai_encode_text():
    state = _tiny_clip_state()
    model = OpenAICLIPText.from_state_dict(state)
    assert model.config() == {"vocab_size": 40, "context_length": 16, "width": 128, "heads": 2, "layers": 2,
                              "embed_dim": 32}  # fmt: skip
    ids = _tiny_ids(4, seed=1)
    with torch.no_grad():
        ours, ref = model.encode_text(ids), ref_encode_text(state, ids)
    assert ours.shape == (4, 32)
    assert max(rel_err_per_sample(ours, ref)) <= TOL
    # CLIP's text features depend on the tokens up to EOT only (causal mask): padding after it is irrelevant.
    padded = ids.clone()
    padded[0, -1] = 5
    with torch.no_grad():
        assert torch.allclose(model.encode_text(padded)[0], ours[0], atol=1e-6)


def test_clip_text_rounds_exactly_the_fp16_converted_tensors():
    state = _tiny_clip_state()
    model = OpenAICLIPText.from_state_dict(state)
    got = model.state_dict()
    text_keys = set(clip_text_shapes(**TINY_CLIP))
    assert set(got) == text_keys
    rounded = {k for k in text_keys if k == "text_projection" or k.endswith(CLIP_FP16)}
    assert len(rounded) == 1 + 8 * TINY_CLIP["layers"]
    for k in text_keys:
        if k in rounded:
            assert torch.equal(got[k], state[k].half().float()) and not torch.equal(got[k], state[k]), k
        else:
            assert torch.equal(got[k], state[k]), k  # embeddings and LayerNorms stay as stored
    assert sorted(rounded) == sorted(model.fp16_keys())
    # An fp16 checkpoint (what VPP saves) loads to the same fp32 values.
    as_half = {k: (v.half() if v.is_floating_point() else v) for k, v in state.items()}
    again = OpenAICLIPText.from_state_dict(as_half).state_dict()
    assert all(torch.equal(again[k], got[k]) for k in rounded)


def test_clip_text_loads_strictly_and_round_trips_its_config():
    state = _tiny_clip_state()
    missing = dict(state)
    del missing["transformer.resblocks.1.mlp.c_fc.bias"]
    with pytest.raises(ValueError, match=re.escape("transformer.resblocks.1.mlp.c_fc.bias")):
        OpenAICLIPText.from_state_dict(missing)
    with pytest.raises(ValueError, match="transformer.resblocks.0.attn.extra"):
        OpenAICLIPText.from_state_dict({**state, "transformer.resblocks.0.attn.extra": torch.zeros(1)})
    with pytest.raises(ValueError, match="text_projection"):
        OpenAICLIPText.from_state_dict({k: v for k, v in state.items() if k != "text_projection"})
    assert all(k.startswith(UNUSED_CLIP_PREFIXES) for k in set(state) - set(clip_text_shapes(**TINY_CLIP)))
    model = OpenAICLIPText.from_state_dict(state)
    twin = OpenAICLIPText.from_config(model.config())
    assert {k: v.shape for k, v in twin.state_dict().items()} == {k: v.shape for k, v in model.state_dict().items()}
    with pytest.raises(ValueError, match=r"\(B, 16\)"):
        model.encode_text(torch.zeros(2, 15, dtype=torch.long))


def test_tokenize_is_openai_layout(tmp_path):
    tok, vocab = _tiny_bpe_tokenizer(tmp_path / "tok")
    ids = tokenize(tok, ["Open the drawer", "the  cat"], context_length=12)
    sot, eot = vocab["<|startoftext|>"], vocab["<|endoftext|>"]
    word = [vocab[c] for c in "drawe"] + [vocab["r</w>"]]
    assert ids.dtype == torch.long and ids.shape == (2, 12)
    assert ids[0].tolist() == [sot, vocab["open</w>"], vocab["the</w>"], *word, eot, 0, 0]
    assert ids[1].tolist() == [sot, vocab["the</w>"], vocab["c"], vocab["a"], vocab["t</w>"], eot] + [0] * 6
    with pytest.raises(ValueError, match="'open the drawer'"):
        tokenize(tok, ["open the drawer"], context_length=8)  # 10 tokens with SOT and EOT


def test_clip_text_forward_tokenizes_with_the_attached_tokenizer(tmp_path):
    tok, vocab = _tiny_bpe_tokenizer(tmp_path / "tok")
    shapes = clip_text_shapes(vocab=len(vocab), ctx=12, width=64, layers=1, embed=16)
    state = random_state(shapes, seed=11)
    model = OpenAICLIPText.from_state_dict(state, tokenizer=tok)
    texts = ["open the drawer", "push the block"]
    with torch.no_grad():
        out = model(texts)
        ref = ref_encode_text(state, tokenize(tok, texts, 12))
    assert out.shape == (2, 16) and max(rel_err_per_sample(out, ref)) <= TOL
    with pytest.raises(ValueError, match="tokenizer"):
        OpenAICLIPText.from_state_dict(state)(texts)
