"""OpenAI CLIP's text tower as VPP uses it for its action head's goal (`LangClip` → `clip.encode_text`).

    ids (B, ctx) → token_embedding + positional_embedding → `layers` causal pre-norm blocks (QuickGELU MLP)
    → ln_final → the feature at each row's EOT position (its largest id) @ text_projection → (B, embed_dim)

Parameter names are OpenAI CLIP's state-dict names. VPP's `build_model` stores the Linear / attention weights and
`text_projection` in fp16 (`convert_weights`); `from_state_dict` rounds exactly those to fp16 values and keeps
fp32 tensors, so an fp32 checkpoint gives VPP's weights. Activations here are fp32. VPP's `LangClip` runs the
model in fp16 on GPU (LayerNorms in fp32), which moves the embedding by ~1e-3 relative (1.1–1.6e-3 measured at
CLIP's init and real widths): more than the 1e-4 our tests allow, which is why they compare with an fp32
computation of VPP's function, and what remains between our goal vector and the one VPP's head was trained on.
"""

from __future__ import annotations

import re
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# Keys of a full OpenAI CLIP state dict that the text tower does not read: the image tower, the contrastive
# temperature, and the metadata entries of the JIT archives (`build_model` deletes those before loading).
UNUSED_CLIP_PREFIXES: tuple[str, ...] = ("visual.", "logit_scale", "input_resolution", "context_length", "vocab_size")

_SOT, _EOT = "<|startoftext|>", "<|endoftext|>"


class _TextAttention(nn.Module):
    """Causal multi-head self-attention with nn.MultiheadAttention's parameter layout (in_proj, out_proj)."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.in_proj_weight = nn.Parameter(torch.empty(3 * width, width))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * width))
        self.out_proj = nn.Linear(width, width)
        nn.init.xavier_uniform_(self.in_proj_weight)

    def forward(self, x: Tensor) -> Tensor:
        b, n, d = x.shape  # batch-first here; CLIP permutes to (n, b, d) for nn.MultiheadAttention, same function
        qkv = F.linear(x, self.in_proj_weight, self.in_proj_bias).reshape(b, n, 3, self.heads, d // self.heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each (B, H, n, d_h)
        # CLIP's additive mask (−inf above the diagonal) over its full context: square causal attention.
        y = F.scaled_dot_product_attention(q, k, v, is_causal=True)
        return self.out_proj(y.transpose(1, 2).reshape(b, n, d))


class _QuickGELU(nn.Module):
    def forward(self, x: Tensor) -> Tensor:
        return x * torch.sigmoid(1.702 * x)  # CLIP's activation, not erf-GELU


class _ResidualBlock(nn.Module):
    """x += attn(ln_1(x)); x += mlp(ln_2(x)) (CLIP's ResidualAttentionBlock)."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.attn = _TextAttention(width, heads)
        self.ln_1 = nn.LayerNorm(width)
        self.mlp = nn.Sequential()
        self.mlp.add_module("c_fc", nn.Linear(width, 4 * width))
        self.mlp.add_module("gelu", _QuickGELU())
        self.mlp.add_module("c_proj", nn.Linear(4 * width, width))
        self.ln_2 = nn.LayerNorm(width)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.attn(self.ln_1(x))
        return x + self.mlp(self.ln_2(x))


class _Transformer(nn.Module):
    def __init__(self, width: int, layers: int, heads: int):
        super().__init__()
        self.resblocks = nn.Sequential(*(_ResidualBlock(width, heads) for _ in range(layers)))


def tokenize(tokenizer: Any, texts: list[str], context_length: int) -> Tensor:
    """(B, ctx) ids [SOT, BPE…, EOT, 0…] as OpenAI's `clip.tokenize` (no truncation), via a HF CLIPTokenizer."""
    # HF's CLIPTokenizer holds OpenAI's BPE vocabulary and merges; its text clean-up without ftfy (lower-case,
    # whitespace collapse) equals OpenAI's for plain-ASCII instructions like CALVIN's.
    if isinstance(texts, str):
        raise TypeError("texts must be a list of strings, not one string")
    sot, eot = tokenizer.convert_tokens_to_ids(_SOT), tokenizer.convert_tokens_to_ids(_EOT)
    out = torch.zeros(len(texts), context_length, dtype=torch.long)  # OpenAI pads with id 0, not with EOT
    for i, text in enumerate(texts):
        ids = [sot, *tokenizer.encode(text, add_special_tokens=False), eot]
        if len(ids) > context_length:
            raise ValueError(
                f"instruction {text!r} is {len(ids)} tokens with start and end, longer than CLIP's context "
                f"length {context_length} (OpenAI's tokenize refuses it too)"
            )
        out[i, : len(ids)] = torch.tensor(ids, dtype=torch.long)
    return out


class OpenAICLIPText(nn.Module):
    """Computes OpenAI CLIP's `encode_text` (VPP's clip.py) with CLIP's text-tower parameter names."""

    def __init__(
        self,
        vocab_size: int = 49408,
        context_length: int = 77,
        width: int = 512,
        heads: int = 8,
        layers: int = 12,
        embed_dim: int = 512,
        tokenizer: Any = None,
    ):
        super().__init__()
        if heads < 1 or width % heads:
            raise ValueError(f"CLIP text width {width} is not divisible by {heads} heads")
        self._widths = {
            "vocab_size": vocab_size,
            "context_length": context_length,
            "width": width,
            "heads": heads,
            "layers": layers,
            "embed_dim": embed_dim,
        }
        self.tokenizer = tokenizer
        self.context_length = context_length
        self.token_embedding = nn.Embedding(vocab_size, width)
        self.positional_embedding = nn.Parameter(torch.zeros(context_length, width))
        self.transformer = _Transformer(width, layers, heads)
        self.ln_final = nn.LayerNorm(width)
        self.text_projection = nn.Parameter(torch.zeros(width, embed_dim))
        # CLIP's initialize_parameters, for a model built without a checkpoint (tests, shape checks).
        nn.init.normal_(self.token_embedding.weight, std=0.02)
        nn.init.normal_(self.positional_embedding, std=0.01)
        nn.init.normal_(self.text_projection, std=width**-0.5)

    def config(self) -> dict[str, int]:
        """The widths (vocab_size, context_length, width, heads, layers, embed_dim), e.g. to save with the weights."""
        return dict(self._widths)

    @classmethod
    def from_config(cls, config: dict[str, int], tokenizer: Any = None) -> OpenAICLIPText:
        """An untrained tower of the widths `config()` returned."""
        return cls(**config, tokenizer=tokenizer)

    def fp16_keys(self) -> list[str]:
        """The keys VPP's convert_weights stores in fp16: Linear and attention weights/biases, text_projection."""
        keys = ["text_projection"]
        for name, _ in self.named_parameters():
            if name.startswith("transformer.resblocks.") and (".attn." in name or ".mlp." in name):
                keys.append(name)
        return keys

    @classmethod
    def from_state_dict(cls, state: dict[str, Tensor], tokenizer: Any = None) -> OpenAICLIPText:
        """The text tower of an OpenAI CLIP state dict, widths inferred as CLIP's build_model does; strict."""
        for key in ("text_projection", "positional_embedding", "token_embedding.weight", "ln_final.weight"):
            if key not in state:
                raise ValueError(f"CLIP state dict has no {key!r}: not an OpenAI CLIP text tower")
        width = state["ln_final.weight"].shape[0]
        if width < 64:
            raise ValueError(f"CLIP text width {width} < 64: CLIP's build_model gives width // 64 = 0 heads")
        block_ids = {m.group(1) for k in state if (m := re.match(r"transformer\.resblocks\.(\d+)\.", k))}
        model = cls(
            vocab_size=state["token_embedding.weight"].shape[0],
            context_length=state["positional_embedding"].shape[0],
            width=width,
            heads=width // 64,  # CLIP's rule
            layers=len(block_ids),
            embed_dim=state["text_projection"].shape[1],
            tokenizer=tokenizer,
        )
        own = model.state_dict()
        unexpected = [k for k in state if k not in own and not k.startswith(UNUSED_CLIP_PREFIXES)]
        if unexpected:
            raise ValueError(f"unexpected CLIP keys (neither text tower nor UNUSED_CLIP_PREFIXES): {unexpected}")
        missing = [k for k in own if k not in state]
        if missing:
            raise ValueError(f"CLIP state dict lacks text-tower keys: {missing}")
        half = set(model.fp16_keys())
        loaded = {}
        for key, ref in own.items():
            t = state[key]
            if t.shape != ref.shape:
                raise ValueError(f"CLIP key {key!r} has shape {tuple(t.shape)}, expected {tuple(ref.shape)}")
            # VPP's weights: fp16 values for what convert_weights converts, the checkpoint's values elsewhere.
            loaded[key] = t.detach().to(torch.float16).to(torch.float32) if key in half else t.detach().float()
        model.load_state_dict(loaded, strict=True)
        return model.eval()

    def encode_text(self, ids: Tensor) -> Tensor:
        """(B, embed_dim) text features of token ids (B, ctx) at each row's EOT (= largest id): CLIP encode_text."""
        if ids.ndim != 2 or ids.shape[1] != self.context_length:
            raise ValueError(f"CLIP token ids must be (B, {self.context_length}), got {tuple(ids.shape)}")
        x = self.token_embedding(ids) + self.positional_embedding  # (B, ctx, W)
        for blk in self.transformer.resblocks:
            x = blk(x)
        x = self.ln_final(x)
        eot = ids.argmax(dim=-1)  # first position of the row's largest id, as CLIP
        return x[torch.arange(x.shape[0], device=x.device), eot] @ self.text_projection

    def forward(self, texts: list[str]) -> Tensor:
        """(B, embed_dim) features of instructions, tokenised with the attached CLIPTokenizer."""
        if self.tokenizer is None:
            raise ValueError("OpenAICLIPText has no tokenizer: pass tokenizer= (a transformers CLIPTokenizer)")
        ids = tokenize(self.tokenizer, texts, self.context_length)
        return self.encode_text(ids.to(self.positional_embedding.device))
