"""Plain re-derivations of VPP's heads, written from VPP's code in torch.nn.functional ops on state dicts with VPP's
key names (policy_models/module/Video_Former.py, edm_diffusion/score_wrappers.py, module/diffusion_decoder.py,
module/transformers/transformer_blocks.py, module/clip.py) — not from ours; plus the shapes of VPP's parameters,
so that tests can build a VPP-named checkpoint without our modules. Importable: tests/ is on sys.path.
"""

from __future__ import annotations

import json
import math

import torch
import torch.nn.functional as F
from torch import Tensor

from vampo.models.presets import AGMConfig

TOL = 1e-4


def rel_err_per_sample(ours: Tensor, ref: Tensor) -> list[float]:
    """max|ours − ref| / max|ref| for every batch element."""
    return [float((o - r).abs().max() / r.abs().max()) for o, r in zip(ours, ref, strict=True)]


def random_state(shapes: dict[str, tuple[int, ...]], seed: int, dtype: torch.dtype = torch.float32):
    """Random weights at init scale: matrices of std 1/√(3·fan_in) (PyTorch's default Linear init, which VPP's
    Video Former keeps; its AGM's N(0, 0.02) is the same order), LayerNorm weights near 1, small biases."""
    g = torch.Generator().manual_seed(seed)
    out = {}
    for key, shape in shapes.items():
        z = torch.randn(shape, generator=g, dtype=dtype)
        if key.endswith("weight") and len(shape) == 2:
            out[key] = z / math.sqrt(3 * shape[1])
        elif key.endswith("weight"):
            out[key] = 1 + 0.1 * z
        elif key.endswith("bias"):
            out[key] = 0.1 * z
        else:  # latents, embeddings, projections
            out[key] = z / math.sqrt(shape[0]) if key == "text_projection" else z
    return out


def _ln(x: Tensor, state: dict[str, Tensor], prefix: str) -> Tensor:
    return F.layer_norm(x, x.shape[-1:], state[prefix + ".weight"], state.get(prefix + ".bias"), 1e-5)


def _lin(x: Tensor, state: dict[str, Tensor], prefix: str) -> Tensor:
    return F.linear(x, state[prefix + ".weight"], state.get(prefix + ".bias"))


def _heads(x: Tensor, h: int) -> Tensor:
    b, n, _ = x.shape
    return x.reshape(b, n, h, -1).permute(0, 2, 1, 3)  # 'b n (h d) -> b h n d'


def _merge(x: Tensor) -> Tensor:
    b, h, n, d = x.shape
    return x.permute(0, 2, 1, 3).reshape(b, n, h * d)


def vpp_video_former_shapes(c: int, d: int, depth: int, heads: int, dim_head: int, t: int, n: int):
    """Every parameter of VPP's Video_Former_3D(use_temporal=True), keys without `Video_Former.`."""
    inner = heads * dim_head
    s = {
        "goal_emb.0.weight": (2 * d, c),
        "goal_emb.0.bias": (2 * d,),
        "goal_emb.2.weight": (d, 2 * d),
        "goal_emb.2.bias": (d,),
        "latents": (t, n, d),
        "time_pos_emb": (t, 1, d),
        "norm.weight": (d,),
        "norm.bias": (d,),
    }
    for i in range(depth):
        p = f"layers.{i}."
        for ln in ("norm_media", "norm_latents"):
            s[p + f"0.{ln}.weight"], s[p + f"0.{ln}.bias"] = (d,), (d,)
        for w in ("to_q", "to_k", "to_v"):
            s[p + f"0.{w}.weight"] = (inner, d)
        s[p + "0.to_out.weight"] = (d, inner)
        s[p + "1.qkv.weight"], s[p + "1.qkv.bias"] = (3 * d, d), (3 * d,)
        s[p + "1.proj.weight"], s[p + "1.proj.bias"] = (d, d), (d,)
        s[p + "2.0.weight"], s[p + "2.0.bias"] = (d,), (d,)
        s[p + "2.1.weight"], s[p + "2.3.weight"] = (4 * d, d), (d, 4 * d)
    return s


def ref_video_former(state: dict[str, Tensor], x: Tensor, depth: int, heads: int, dim_head: int) -> Tensor:
    """VPP's Video_Former_3D.forward(x) with use_temporal=True, mask=None, extra=None."""
    b, t, _, _ = x.shape
    d = state["norm.weight"].shape[0]
    # time_pos_emb[:T] → (B, T, 1, D), added after goal_emb to the features only
    pos = state["time_pos_emb"][:t].unsqueeze(0).expand(b, -1, -1, -1)
    xf = _lin(F.gelu(_lin(x, state, "goal_emb.0")), state, "goal_emb.2") + pos
    xf = xf.reshape(b * t, xf.shape[2], d)  # 'b T n d -> (b T) n d'
    lat = state["latents"].unsqueeze(0).expand(b, -1, -1, -1)
    n = lat.shape[2]
    lat = lat.reshape(b * t, n, d)
    for i in range(depth):
        p = f"layers.{i}."
        # PerceiverAttentionLayer(features=xf, latents=lat)
        xm, lm = _ln(xf, state, p + "0.norm_media"), _ln(lat, state, p + "0.norm_latents")
        q = _heads(F.linear(lm, state[p + "0.to_q.weight"]), heads) * dim_head**-0.5
        kv_in = torch.cat([xm, lm], dim=-2)
        k = _heads(F.linear(kv_in, state[p + "0.to_k.weight"]), heads)
        v = _heads(F.linear(kv_in, state[p + "0.to_v.weight"]), heads)
        sim = torch.einsum("bhqd,bhfd->bhqf", q, k)
        sim = sim - sim.amax(dim=-1, keepdim=True)
        out = torch.einsum("bhqf,bhfv->bhqv", sim.softmax(dim=-1), v)
        lat = lat + F.linear(_merge(out), state[p + "0.to_out.weight"])
        # '(b T) q d -> (b q) T d', then timm-style Attention(qkv_bias=True) with a float mask of ones
        lat = lat.reshape(b, t, n, d).permute(0, 2, 1, 3).reshape(b * n, t, d)
        hd = d // heads
        qkv = _lin(lat, state, p + "1.qkv").reshape(b * n, t, 3, heads, hd).permute(2, 0, 3, 1, 4)
        scores = qkv[0] @ qkv[1].transpose(-2, -1) / math.sqrt(hd) + torch.ones(t, t)
        y = (scores.softmax(dim=-1) @ qkv[2]).transpose(1, 2).reshape(b * n, t, d)
        lat = lat + _lin(y, state, p + "1.proj")
        lat = lat.reshape(b, n, t, d).permute(0, 2, 1, 3).reshape(b * t, n, d)
        # feed_forward_layer: LayerNorm, Linear (no bias), GELU, Linear (no bias)
        h = F.gelu(F.linear(_ln(lat, state, p + "2.0"), state[p + "2.1.weight"]))
        lat = lat + F.linear(h, state[p + "2.3.weight"])
    lat = lat.reshape(b, -1, n, d).reshape(b, -1, d)  # 'b T q d -> b (T q) d'
    return _ln(lat, state, "norm")


def vpp_inner_model_shapes(cfg: AGMConfig, proprio_dim: int = 8) -> dict[str, tuple[int, ...]]:
    """Every parameter of VPP's GCDenoiser.inner_model (DiffusionTransformer, use_mlp_goal, bias=False)."""
    d, g, a = cfg.dim, cfg.goal_dim, cfg.action_dim
    seq_size = 1 + cfg.num_obs_tokens + cfg.chunk  # goal_seq_len + obs_seq_len · n_obs_token + action_seq_len
    s = {
        "tok_emb.weight": (d, d),
        "tok_emb.bias": (d,),
        "pos_emb": (1, seq_size, d),
        "action_emb.weight": (d, a),
        "action_emb.bias": (d,),
        "action_pred.weight": (a, d),
        "action_pred.bias": (a,),
        "sigma_emb.1.weight": (2 * d, d),
        "sigma_emb.1.bias": (2 * d,),
        "sigma_emb.3.weight": (d, 2 * d),
        "sigma_emb.3.bias": (d,),
        "proprio_emb.0.weight": (2 * d, proprio_dim),
        "proprio_emb.0.bias": (2 * d,),
        "proprio_emb.2.weight": (d, 2 * d),
        "proprio_emb.2.bias": (d,),
        "encoder.ln.weight": (d,),
        "decoder.ln.weight": (d,),
    }
    for mlp in ("goal_emb", "lang_emb"):
        s[f"{mlp}.0.weight"], s[f"{mlp}.0.bias"] = (2 * d, g), (2 * d,)
        s[f"{mlp}.2.weight"], s[f"{mlp}.2.bias"] = (d, 2 * d), (d,)

    def attention(p: str) -> None:
        for w in ("key", "query", "value"):
            s[f"{p}.{w}.weight"], s[f"{p}.{w}.bias"] = (d, d), (d,)
        s[f"{p}.c_proj.weight"] = (d, d)

    for stack, n in (("encoder", cfg.encoder_layers), ("decoder", cfg.decoder_layers)):
        for i in range(n):
            p = f"{stack}.blocks.{i}"
            s[f"{p}.ln_1.weight"], s[f"{p}.ln_2.weight"] = (d,), (d,)
            attention(f"{p}.attn")
            s[f"{p}.mlp.c_fc.weight"], s[f"{p}.mlp.c_proj.weight"] = (4 * d, d), (d, 4 * d)
            if stack == "decoder":
                attention(f"{p}.cross_att")
                s[f"{p}.ln3.weight"], s[f"{p}.ln3.bias"] = (d,), (d,)
                s[f"{p}.adaLN_zero.modulation.1.weight"] = (6 * d, d)
                s[f"{p}.adaLN_zero.modulation.1.bias"] = (6 * d,)
    return s


def _ref_attention(state, p, x, context, heads, causal, cross_mask="top_left"):
    """VPP's transformer_blocks.Attention with SDPA (flash path), eval mode."""
    src = x if context is None else context
    q, k, v = (_heads(_lin(z, state, f"{p}.{w}"), heads) for z, w in ((x, "query"), (src, "key"), (src, "value")))
    scores = q @ k.transpose(-2, -1) / math.sqrt(q.shape[-1])
    if causal:
        t, m = scores.shape[-2:]
        i, j = torch.arange(t)[:, None], torch.arange(m)[None, :]
        # SDPA's is_causal: query i keeps key j ≤ i, counted from the top left even when t ≠ m.
        allowed = {"top_left": j <= i, "bottom_right": j <= i + (m - t), "none": torch.ones(t, m, dtype=torch.bool)}
        scores = scores.masked_fill(~allowed[cross_mask if context is not None else "top_left"], float("-inf"))
    return F.linear(_merge(scores.softmax(dim=-1) @ v), state[f"{p}.c_proj.weight"])


def _ref_mlp(state, p, x):
    return F.linear(F.gelu(F.linear(x, state[f"{p}.c_fc.weight"])), state[f"{p}.c_proj.weight"])


def ref_inner_model(state, tokens, actions_in, goal, sigma, heads, quirk=None) -> Tensor:
    """VPP's DiffusionTransformer.forward({"state_images": tokens, "modality": "lang"}, actions_in, goal, sigma)."""
    quirk = quirk or {}
    # forward_enc_only: preprocess_goals (2-D → (B, 1, D); no masking at goal_drop 0), lang_emb, tok_emb, concat
    if goal.ndim == 2:
        goal = goal[:, None]
    goal_x = _lin(F.gelu(_lin(goal, state, "lang_emb.0")), state, "lang_emb.2")
    h = torch.cat([goal_x, _lin(tokens, state, "tok_emb")], dim=1)
    n_enc = len({k.split(".")[2] for k in state if k.startswith("encoder.blocks.")})
    for i in range(n_enc):
        p = f"encoder.blocks.{i}"
        h = h + _ref_attention(state, f"{p}.attn", _ln(h, state, f"{p}.ln_1"), None, heads, causal=False)
        h = h + _ref_mlp(state, f"{p}.mlp", _ln(h, state, f"{p}.ln_2"))
    context = _ln(h, state, "encoder.ln")
    # forward_dec_only: sigma_emb(SinusoidalPosEmb(log σ / 4)), action_emb, decoder, action_pred
    s = (sigma.log() / 4)[:, None]  # (B, 1)
    half = state["sigma_emb.1.weight"].shape[1] // 2
    freqs = torch.exp(torch.arange(half) * -(math.log(10000) / (half - 1)))
    e = s[:, :, None] * freqs[None, None, :]  # x[:, None] * emb[None, :] on a (B, 1) input
    e = torch.cat([e.sin(), e.cos()], dim=-1)  # (B, 1, D)
    emb_t = _lin(F.mish(_lin(e, state, "sigma_emb.1")), state, "sigma_emb.3")
    x = _lin(actions_in, state, "action_emb")
    n_dec = len({k.split(".")[2] for k in state if k.startswith("decoder.blocks.")})
    for i in range(n_dec):
        p = f"decoder.blocks.{i}"
        mod = _lin(F.silu(emb_t), state, f"{p}.adaLN_zero.modulation.1").chunk(6, dim=-1)
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = mod
        if quirk.get("adaln") == "dit":
            scale_msa, scale_mlp = 1 + scale_msa, 1 + scale_mlp
        x_attn = shift_msa + _ln(x, state, f"{p}.ln_1") * scale_msa
        x = x + gate_msa * _ref_attention(state, f"{p}.attn", x_attn, None, heads, causal=True)
        cross_mask = quirk.get("cross_mask", "top_left")
        x = x + _ref_attention(state, f"{p}.cross_att", _ln(x, state, f"{p}.ln3"), context, heads, True, cross_mask)
        x_mlp = shift_mlp + _ln(x, state, f"{p}.ln_2") * scale_mlp
        x = x + gate_mlp * _ref_mlp(state, f"{p}.mlp", x_mlp)
    return _lin(_ln(x, state, "decoder.ln"), state, "action_pred")


def ref_gc_denoiser_forward(state, tokens, actions, goal, sigma, heads, sigma_data=0.5, quirk=None) -> Tensor:
    """VPP's GCDenoiser.forward(state, action, goal, sigma): inner(c_in·a)·c_out + a·c_skip."""
    c_skip = sigma_data**2 / (sigma**2 + sigma_data**2)
    c_out = sigma * sigma_data / (sigma**2 + sigma_data**2) ** 0.5
    c_in = 1 / (sigma**2 + sigma_data**2) ** 0.5
    c_skip, c_out, c_in = (c[:, None, None] for c in (c_skip, c_out, c_in))
    return ref_inner_model(state, tokens, actions * c_in, goal, sigma, heads, quirk) * c_out + actions * c_skip


CLIP_FP16 = ("attn.in_proj_weight", "attn.in_proj_bias", "attn.out_proj.weight", "attn.out_proj.bias",
             "mlp.c_fc.weight", "mlp.c_fc.bias", "mlp.c_proj.weight", "mlp.c_proj.bias")  # fmt: skip


def clip_text_shapes(vocab: int, ctx: int, width: int, layers: int, embed: int) -> dict[str, tuple[int, ...]]:
    """OpenAI CLIP's text-tower state-dict entries."""
    s = {
        "token_embedding.weight": (vocab, width),
        "positional_embedding": (ctx, width),
        "ln_final.weight": (width,),
        "ln_final.bias": (width,),
        "text_projection": (width, embed),
    }
    for i in range(layers):
        p = f"transformer.resblocks.{i}."
        s[p + "attn.in_proj_weight"], s[p + "attn.in_proj_bias"] = (3 * width, width), (3 * width,)
        s[p + "attn.out_proj.weight"], s[p + "attn.out_proj.bias"] = (width, width), (width,)
        s[p + "mlp.c_fc.weight"], s[p + "mlp.c_fc.bias"] = (4 * width, width), (4 * width,)
        s[p + "mlp.c_proj.weight"], s[p + "mlp.c_proj.bias"] = (width, 4 * width), (width,)
        for ln in ("ln_1", "ln_2"):
            s[p + f"{ln}.weight"], s[p + f"{ln}.bias"] = (width,), (width,)
    return s


def vpp_converted(state: dict[str, Tensor]) -> dict[str, Tensor]:
    """The values VPP's model holds after build_model: convert_weights' fp16 tensors, the rest as given."""
    return {
        k: v.half().float() if k == "text_projection" or k.endswith(CLIP_FP16) else v.float() for k, v in state.items()
    }


def ref_encode_text(state: dict[str, Tensor], ids: Tensor) -> Tensor:
    """CLIP.encode_text(ids) (VPP's module/clip.py) in fp32 on VPP's converted weights, CLIP's (L, N, D) layout."""
    w = vpp_converted(state)
    width = w["ln_final.weight"].shape[0]
    heads = width // 64
    x = w["token_embedding.weight"][ids] + w["positional_embedding"]
    x = x.permute(1, 0, 2)  # NLD -> LND
    n_ctx = x.shape[0]
    mask = torch.full((n_ctx, n_ctx), float("-inf")).triu(1)
    layers = len({k.split(".")[2] for k in w if k.startswith("transformer.resblocks")})
    for i in range(layers):
        p = f"transformer.resblocks.{i}."
        h = _ln(x, w, p + "ln_1")
        q, k, v = F.linear(h, w[p + "attn.in_proj_weight"], w[p + "attn.in_proj_bias"]).chunk(3, dim=-1)
        # nn.MultiheadAttention: (L, N, E) → (N·H, L, E/H), scores scaled by (E/H)^-½, additive mask
        q, k, v = (z.reshape(n_ctx, -1, width // heads).transpose(0, 1) for z in (q, k, v))
        att = (q / math.sqrt(width // heads)) @ k.transpose(-2, -1) + mask
        y = (att.softmax(dim=-1) @ v).transpose(0, 1).reshape(n_ctx, -1, width)
        x = x + _lin(y, w, p + "attn.out_proj")
        h = _lin(_ln(x, w, p + "ln_2"), w, p + "mlp.c_fc")
        x = x + _lin(h * torch.sigmoid(1.702 * h), w, p + "mlp.c_proj")
    x = _ln(x.permute(1, 0, 2), w, "ln_final")
    return x[torch.arange(x.shape[0]), ids.argmax(dim=-1)] @ w["text_projection"]


def tiny_bpe_vocab() -> tuple[dict[str, int], list[str]]:
    """(vocab, merges) of a tiny CLIP BPE: tokens a–z, a few real merges ('the', 'open'), CLIP's special tokens."""
    letters = [chr(c) for c in range(ord("a"), ord("z") + 1)]
    vocab = {t: i for i, t in enumerate(letters + [c + "</w>" for c in letters])}
    merges = ["t h", "th e</w>", "o p", "op e", "ope n</w>"]
    for m in merges:
        vocab[m.replace(" ", "")] = len(vocab)
    vocab["<|startoftext|>"], vocab["<|endoftext|>"] = len(vocab), len(vocab) + 1  # the largest ids, as in CLIP
    return vocab, merges


def _tiny_bpe_tokenizer(path):
    """A CLIPTokenizer of `tiny_bpe_vocab()`, written to `path`."""
    from transformers import CLIPTokenizer

    vocab, merges = tiny_bpe_vocab()
    path.mkdir(parents=True, exist_ok=True)
    (path / "vocab.json").write_text(json.dumps(vocab))
    (path / "merges.txt").write_text("#version: 0.2\n" + "\n".join(merges) + "\n")
    return CLIPTokenizer(str(path / "vocab.json"), str(path / "merges.txt")), vocab
