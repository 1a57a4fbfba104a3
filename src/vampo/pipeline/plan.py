"""`vampo plan`: the per-rank GPU memory of a training stage, worked out before it is launched (docs/design.md §14).

The stage's config is resolved exactly as the stage resolves it (preset YAML ← `key=value` overrides, the stage's
own checks). Its models are built on the meta device — no weights allocated, no checkpoint read beyond its
config.json files — and counted exactly: trained weights, their gradients, AdamW's two moments, the EMA and
KL-reference copies, and the frozen parts (VAE, text and goal encoders, the frozen VPM of train-agm).

Activations are measured, not modelled: the stage's own code (`rollout`, `evaluate_step` + `grpo_loss` and its
backward, `denoising_loss`, the first-step feature hooks, `ActionGenerationModel.loss`, AdamW's step) runs on fake
tensors at the config's exact shapes (`vampo.pipeline.fake_memory`), and each phase's peak is the largest sum of
bytes its live tensors hold at one time. Per rank:

    peak = resident (weights, moments, EMA, reference, frozen, buffers that outlive a phase)
           + max over phases (phase peak + the gradients where they exist during it)

What is not modelled: the CUDA caching allocator's rounding and fragmentation, cuDNN/cuBLAS workspaces and the CUDA
context, and kernel choices that differ between CPU and CUDA (the fake tensors run CPU kernels; CUDA autocast's
float32 list is emulated). `benchmarks/gpu_check.py` measures the real peak of the same settings for comparison.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from vampo.config import load_config
from vampo.pipeline.fake_memory import FakeRun

GiB = 2**30
# GPU sizes the plan answers for, in GiB (an "80 GB" A100/H100 has 80 GiB, a "40 GB" A100 40, a "24 GB" card 24).
GPUS: tuple[tuple[str, int], ...] = (("80 GB", 80), ("40 GB", 40), ("24 GB", 24))
# A plan "fits" up to this share of the card: the rest is for what it does not model (CUDA context, allocator
# fragmentation, cuDNN workspaces); between it and 100 % it is "tight".
FIT_SHARE = 0.9

STAGE_NAMES = ("post-train", "pretrain-vpm", "train-agm")

METHOD = (
    "weights, gradients, optimizer state, EMA/reference copies and frozen parts: exact parameter and buffer counts "
    "of the models built on the meta device × their dtypes. Activations: the stage's own forward/backward code run "
    "on fake tensors at this config's shapes; a phase's figure is the peak of its live tensor bytes (storages "
    "counted once), CUDA autocast's float32 ops emulated, CUDA assumed."
)
ACCURACY = (
    "the fake run is the stages' own code: in fp32 on the CPU its peaks equal a real run's live tensor bytes to within "
    "a few hundred bytes (tests/pipeline/test_plan.py); under bf16/fp16 it follows CUDA autocast's float32 list, "
    "not the CPU's. Not modelled: the CUDA allocator's rounding and fragmentation, cuDNN/cuBLAS workspaces, the CUDA "
    "context, kernels that save different tensors on CUDA. Not yet compared with a GPU: benchmarks/gpu_check.py "
    "measures torch.cuda.max_memory_allocated for the same settings."
)


# ---- the result ------------------------------------------------------------------------------------------------


@dataclass
class Row:
    """Memory resident for the whole run (or, for `gradients`, during the update and the optimizer step)."""

    name: str
    dtype: str  # "fp32", "bf16", "-" (off), or several joined by "+"
    bytes: int
    detail: str  # what sets it


@dataclass
class Phase:
    """One measured phase: the peak bytes its tensors hold above the resident rows."""

    name: str
    detail: str  # shapes it runs at
    bytes: int  # its own tensors at their peak (activations, temporaries), gradients not included
    total: int  # what it adds to the resident rows at its worst moment, the gradients that exist then included
    with_gradients: bool  # parameter gradients exist during it (all of them, or those its backward has made)


@dataclass
class MemoryPlan:
    """What `vampo plan` prints: resident rows, the gradients, measured phases, the per-rank peak."""

    stage: str
    preset: str
    model: str
    knobs: dict[str, Any]
    resident: list[Row]
    gradients: Row
    phases: list[Phase]
    notes: list[str] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def resident_bytes(self) -> int:
        return sum(r.bytes for r in self.resident)

    @property
    def peak_phase(self) -> Phase:
        """The phase that adds the most to the resident rows (gradients that exist during it included)."""
        return max(self.phases, key=lambda p: p.total)

    @property
    def total_bytes(self) -> int:
        return self.resident_bytes + self.peak_phase.total

    def fits(self) -> dict[str, str]:
        """Per GPU size: "fits" (≤ FIT_SHARE of it), "tight" (≤ 100 %) or "no"."""
        out = {}
        for name, gib in GPUS:
            share = self.total_bytes / (gib * GiB)
            out[name] = "fits" if share <= FIT_SHARE else "tight" if share <= 1 else "no"
        return out

    def to_json(self) -> dict[str, Any]:
        """The plan as one JSON-safe dict (`vampo plan --json`)."""

        def gib(n: int) -> float:
            return round(n / GiB, 3)

        return {
            "stage": self.stage,
            "preset": self.preset,
            "model": self.model,
            "knobs": self.knobs,
            "resident": [{**dataclasses.asdict(r), "gib": gib(r.bytes)} for r in self.resident],
            "gradients": {**dataclasses.asdict(self.gradients), "gib": gib(self.gradients.bytes)},
            "phases": [{**dataclasses.asdict(p), "gib": gib(p.bytes)} for p in self.phases],
            "resident_gib": gib(self.resident_bytes),
            "peak_phase": self.peak_phase.name,
            "total_bytes": self.total_bytes,
            "total_gib": gib(self.total_bytes),
            "fits": self.fits(),
            "fit_share": FIT_SHARE,
            "method": METHOD,
            "accuracy": ACCURACY,
            "notes": self.notes,
            "wall_s": round(self.wall_s, 2),
        }


def human_bytes(n: int) -> str:
    """A byte count in GiB, MiB, KiB or B (powers of 2), 2 decimals."""
    for unit, size in (("GiB", GiB), ("MiB", 2**20), ("KiB", 2**10)):
        if abs(n) >= size:
            return f"{n / size:.2f} {unit}"
    return f"{n} B"


def format_plan(plan: MemoryPlan) -> str:
    """The human-readable table of a plan."""
    lines = [f"vampo plan: {plan.stage}, preset {plan.preset} — GPU memory per rank (GiB = 2^30 bytes; CUDA assumed)",
             f"model: {plan.model}",
             "knobs: " + ", ".join(f"{k}={v}" for k, v in plan.knobs.items()), ""]  # fmt: skip
    w = max([len(r.name) for r in [*plan.resident, plan.gradients]] + [len(p.name) for p in plan.phases]) + 4
    lines.append(f"{'resident for the whole run':<{w}} {'dtype':<10} {'size':>11}  what sets it")
    for r in plan.resident:
        lines.append(f"  {r.name:<{w - 2}} {r.dtype:<10} {human_bytes(r.bytes):>11}  {r.detail}")
    lines.append(f"{'resident subtotal':<{w}} {'':<10} {human_bytes(plan.resident_bytes):>11}")
    g = plan.gradients
    lines.append(f"{g.name:<{w}} {g.dtype:<10} {human_bytes(g.bytes):>11}  {g.detail}")
    lines += ["", f"{'phases (measured peak above resident)':<{w}} {'':<10} {'size':>11}  runs at"]
    for p in plan.phases:
        mark = f"; with gradients {human_bytes(p.total)}" if p.with_gradients else ""
        lines.append(f"  {p.name:<{w - 2}} {'':<10} {human_bytes(p.bytes):>11}  {p.detail}{mark}")
    pk = plan.peak_phase
    what = f"{pk.name} with gradients" if pk.with_gradients else pk.name
    lines += ["", f"peak per rank: resident {human_bytes(plan.resident_bytes)} + {what} {human_bytes(pk.total)} "
              f"= {human_bytes(plan.total_bytes)}"]  # fmt: skip
    fits = plan.fits()
    lines.append("fits: " + ", ".join(f"{name} {fits[name]} ({plan.total_bytes / (gb * GiB):.0%})" for name, gb in GPUS)
                 + f"   (fits: ≤ {FIT_SHARE:.0%} of the card; tight: ≤ 100 %)")  # fmt: skip
    lines += [f"note: {note}" for note in plan.notes]
    lines += [f"method: {METHOD}", f"accuracy: {ACCURACY}", f"(planned in {plan.wall_s:.1f} s)"]
    return "\n".join(lines)


# ---- counting ----------------------------------------------------------------------------------------------------

_DTYPE = {torch.float32: "fp32", torch.float16: "fp16", torch.bfloat16: "bf16", torch.float64: "fp64"}


def _dtype_name(tensors: list[Tensor]) -> str:
    names = sorted({_DTYPE.get(t.dtype, str(t.dtype).replace("torch.", "")) for t in tensors})
    return "+".join(names) if names else "-"


def _tensors(*modules: nn.Module | None, buffers: bool = True) -> list[Tensor]:
    """Parameters (and buffers) of `modules`, each tensor once."""
    seen: dict[int, Tensor] = {}
    for m in modules:
        if m is None:
            continue
        for p in m.parameters():
            seen.setdefault(id(p), p)
        if buffers:
            for b in m.buffers():
                seen.setdefault(id(b), b)
    return list(seen.values())


def _nbytes(tensors: list[Tensor]) -> int:
    return sum(t.numel() * t.element_size() for t in tensors)


def _count(tensors: list[Tensor]) -> int:
    return sum(t.numel() for t in tensors)


def _row(name: str, tensors: list[Tensor], detail: str, copies: int = 1) -> Row:
    n = _count(tensors)
    return Row(name, _dtype_name(tensors), copies * _nbytes(tensors), detail.format(n=f"{n:,}"))


def _off(name: str, why: str) -> Row:
    return Row(name, "-", 0, why)


def _state_rows(trained: list[nn.Parameter], label: str, loop: Any, optimizer_state: int | None = None,
                optimizer_detail: str = "") -> tuple[list[Row], Row]:  # fmt: skip
    """Weights, optimizer state and EMA of the trained parameters; and their gradient row.

    AdamW's moments are counted (2 × params × their element size); `optimizer_state` gives the measured bytes of
    another optimizer's state (bitsandbytes' 8-bit AdamW).
    """
    e = _elem(trained)
    rows = [_row(f"weights (trained: {label})", trained, "{n} params × " + e)]
    if optimizer_state is None:
        rows.append(_row("AdamW exp_avg + exp_avg_sq", trained, "2 × {n} × " + e + " (moments in the param dtype)",
                         copies=2))  # fmt: skip
    else:
        rows.append(Row(f"optimizer state ({loop.optimizer})", "uint8+fp32", optimizer_state, optimizer_detail))
    rows.append(_row("EMA copy", trained, f"loop.ema_decay = {loop.ema_decay}: " + "{n} × " + e)
                if loop.ema_decay > 0 else _off("EMA copy", "loop.ema_decay = 0 (off)"))  # fmt: skip
    grads = _row("gradients (update, optimizer step)", trained, "{n} × " + e + " (the params' dtype)")
    return rows, grads


def _elem(tensors: list[Tensor]) -> str:
    sizes = sorted({t.element_size() for t in tensors})
    return "/".join(f"{s} B" for s in sizes) if sizes else "0 B"


# ---- building the models on the meta device ---------------------------------------------------------------------


@contextlib.contextmanager
def _meta() -> Iterator[None]:
    """Modules built inside have meta parameters: shapes and dtypes, no storage, no init cost."""
    with torch.device("meta"):
        yield


@dataclass
class _VPMSource:
    """Where the VPM's architecture comes from, resolved without reading weights."""

    cfg: Any  # VPMConfig
    description: str
    folder: Path | None = None  # a VPM folder (its unet/ and vae/ config.json are read)
    clip_in_folder: bool = False  # the folder holds text_encoder/ (a converted VPP checkpoint)


def _vpm_from_folder(path: Path) -> _VPMSource:
    """A VPM folder's configs (unet/config.json, vae/config.json, vampo_vpm.json), checked as loading checks them."""
    from vampo.models.checkpoint import CONFIG, read_json
    from vampo.models.presets import SVD_VPM, VPMConfig
    from vampo.models.vae import vae_config_from_json
    from vampo.models.vpm import meta_unet, stored_conditioning, unet_config_of

    unet = meta_unet(path)
    vae_json = path / "vae" / CONFIG
    vae_cfg = vae_config_from_json(read_json(vae_json), str(vae_json)) if vae_json.is_file() else SVD_VPM.vae
    cond = stored_conditioning(path, vae_cfg.sample_size, unet.config.num_frames)
    cfg = VPMConfig(unet=unet_config_of(unet), vae=vae_cfg, cond=cond)
    return _VPMSource(cfg, f"VPM folder {path}", folder=path, clip_in_folder=(path / "text_encoder").is_dir())


def _vpm_source(value: str, key: str, stage: str) -> _VPMSource:
    """A VPM preset name (tiny, svd) or a VPM folder; `key` names the config key (or flag) it came from."""
    from vampo.models.presets import VPM_PRESETS

    if value in VPM_PRESETS:
        return _VPMSource(VPM_PRESETS[value], f"{value} VPM preset")
    path = Path(value)
    if not path.is_dir():
        raise FileNotFoundError(f"{stage} {key} = {value!r}: neither a VPM preset ({sorted(VPM_PRESETS)}) nor a VPM "
                                "folder")  # fmt: skip
    return _vpm_from_folder(path)


def _clip_config(folder: Path | None) -> tuple[Any, str]:
    """The CLIP text model's config: from a folder (model or pipeline layout), else CLIP ViT-B/32's widths."""
    from transformers import CLIPTextConfig

    if folder is not None:
        model_dir = folder / "text_encoder" if (folder / "text_encoder").is_dir() else folder
        if not (model_dir / "config.json").is_file():
            raise FileNotFoundError(f"missing CLIP text model config: {model_dir / 'config.json'}")
        try:
            return CLIPTextConfig.from_pretrained(str(model_dir), local_files_only=True), f"{model_dir}/config.json"
        except (OSError, ValueError) as e:
            raise ValueError(f"{model_dir / 'config.json'}: not a CLIP text config ({type(e).__name__}: {e})") from e
    # transformers' CLIPTextConfig defaults are clip-vit-base-patch32's text tower (VPP's text_encoder_path).
    return CLIPTextConfig(), "CLIP ViT-B/32 text widths (no CLIP folder given)"


def _build_vpm(src: _VPMSource, with_vae: bool) -> nn.Module:
    """The VPM on the meta device (VideoPredictionModel with its VAE and, from a VPP folder, its CLIP)."""
    from vampo.models.text import CLIPText
    from vampo.models.vae import build_vae
    from vampo.models.vpm import VideoPredictionModel, build_unet

    text = None
    if src.clip_in_folder and src.cfg.cond.text_encoder == "clip":
        from transformers import CLIPTextModelWithProjection

        clip_cfg, _ = _clip_config(src.folder)
        with _meta():
            text = CLIPText(CLIPTextModelWithProjection(clip_cfg), None, src.cfg.cond.text_tokens)
    with _meta():
        return VideoPredictionModel(build_unet(src.cfg.unet), src.cfg, build_vae(src.cfg.vae) if with_vae else None,
                                    text)  # fmt: skip


def _text_encoder(vpm: nn.Module, clip_path: str | None) -> tuple[nn.Module, str]:
    """`vpm.text_encoder_or(clip_path)` on the meta device: the VPM's own CLIP, one built from clip_path, or MiniLM."""
    from vampo.models.text import CLIPText, SentenceEmbeddingText

    c = vpm.cfg.cond
    if c.text_encoder == "minilm":
        return SentenceEmbeddingText(c.text_dim, c.text_tokens), "MiniLM lang_emb (precomputed, no weights)"
    if clip_path is None and vpm.text_encoder is not None:
        return vpm.text_encoder, "CLIP text model of the VPM folder"
    from transformers import CLIPTextModelWithProjection

    clip_cfg, where = _clip_config(Path(clip_path) if clip_path is not None else None)
    if clip_cfg.hidden_size != c.text_dim:
        raise ValueError(f"{where}: CLIP hidden size {clip_cfg.hidden_size} does not match cond.text_dim {c.text_dim}")
    with _meta():
        return CLIPText(CLIPTextModelWithProjection(clip_cfg), None, c.text_tokens), f"CLIP text model ({where})"


def _frozen_rows(named: list[tuple[str, nn.Module | None, str]], trained: list[Tensor]) -> list[Row]:
    """One row per frozen part: its parameters not trained and its buffers, each tensor once over all rows."""
    seen = {id(t) for t in trained}
    rows = []
    for name, module, detail in named:
        ts = [t for t in _tensors(module) if id(t) not in seen]
        seen.update(id(t) for t in ts)
        rows.append(_row(name, ts, "{n} values, " + detail) if ts else _off(name, detail))
    return rows


# ---- shared measurement pieces ----------------------------------------------------------------------------------


def _const(values: list[float]) -> Tensor:
    """A schedule as a fake-mode constant (`torch.tensor` keeps its values, so the samplers' checks can read them)."""
    return torch.tensor(values, dtype=torch.float32)


def _accumulating(loop: Any, backward_passes: int = 1) -> bool:
    """Whether a backward pass can run while all gradients already exist (a later micro-batch, a later step)."""
    return loop.grad_accum > 1 or backward_passes > 1


def _backward_phase(name: str, detail: str, m: Any, grad_bytes: int, accumulating: bool) -> Phase:
    """A forward + backward phase: the first backward makes the gradients as it goes (its measured timeline),
    a later one finds them all there."""
    total = max(m.peak_with_grads, m.peak + grad_bytes if accumulating else 0)
    return Phase(name, detail, m.peak, total, True)


def _optimizer_state_8bit(run: FakeRun, opt: Any, trained: list[nn.Parameter]) -> tuple[int, str]:
    """bitsandbytes' 8-bit AdamW state as its own `init_state` allocates it, measured."""
    group = opt.param_groups[0]
    maps = getattr(opt, "name2qmap", {})
    for key, t in list(maps.items()):  # its real quantisation maps, as fake tensors beside the fake parameters
        maps[key] = run.mode.from_tensor(t)

    def init() -> list:
        for i, p in enumerate(trained):
            opt.init_state(group, p, 0, i)
        return [opt.state]

    m = run.measure(init)
    return m.kept, f"measured from bitsandbytes {type(opt).__name__}.init_state (uint8 moments, fp32 absmax)"


def _optimizer_phase(run: FakeRun, trainer: Any, trained: list[nn.Parameter], grad_bytes: int) -> Phase:
    """clip_grad_norm_ + the optimizer step + EMA lerp: their temporaries, with all gradients there.

    torch's AdamW runs as on CUDA (its foreach implementation, CUDA's default), measured on its first step less
    what the step leaves (the moments, a row of their own). bitsandbytes' 8-bit step is one in-place CUDA kernel:
    only the clipping is measured.
    """
    loop = trainer.loop
    eight_bit = loop.optimizer != "adamw"
    opt = None if eight_bit else torch.optim.AdamW(trained, lr=loop.lr, betas=tuple(loop.adam_betas),
                                                   eps=loop.adam_eps, weight_decay=loop.weight_decay, foreach=True)
    for p in trained:
        p.grad = torch.zeros_like(p)
    shadow = list(trainer.ema.shadow.values()) if trainer.ema is not None else []

    def step() -> list:
        torch.nn.utils.clip_grad_norm_(trained, loop.grad_clip if loop.grad_clip > 0 else float("inf"), foreach=True)
        if opt is not None:
            opt.step()
        if shadow:
            torch._foreach_lerp_(shadow, [p.detach() for p in trained], 0.1)
        return [opt]  # keeps the moments alive, so that `kept` is them

    m = run.measure(step)
    for p in trained:
        p.grad = None
    what = "clip_grad_norm_ + " + ("8-bit AdamW (in place)" if eight_bit else "AdamW foreach") + (
        " + EMA" if shadow else "")  # fmt: skip
    return Phase("optimizer step", what, m.peak - m.kept, m.peak - m.kept + grad_bytes, True)


def _allreduce_phase(trained: list[nn.Parameter], grad_bytes: int) -> Phase:
    """`average_gradients` under torchrun: one flat bucket at a time, closed once it holds BUCKET_BYTES — so it is
    under BUCKET_BYTES + the gradient that closed it (a single gradient of a bucket's size is reduced in place)."""
    from vampo.train.distributed import BUCKET_BYTES

    largest = max(p.numel() * p.element_size() for p in trained)
    bound = min(BUCKET_BYTES + largest, grad_bytes)
    return Phase("gradient all-reduce (torchrun only)", f"bound: {BUCKET_BYTES / 2**20:.0f} MiB buckets + the "
                 f"largest gradient ({largest / 2**20:.1f} MiB); none at world size 1", bound, bound + grad_bytes,
                 True)  # fmt: skip


def _trainer(loop: Any, module: nn.Module, params: list[nn.Parameter] | None, desc: str) -> Any:
    """The stage's `Trainer` on the fake model: its gradient checkpointing, optimizer, scaler, EMA and autocast.

    Made outside the fake mode: an optimizer's set-up may compute with real tensors of its own (bitsandbytes'
    quantisation maps); operations on the fake parameters stay fake anyway.
    """
    from vampo.train import Trainer

    return Trainer(loop, module, params, desc=desc)


# ---- post-train ----------------------------------------------------------------------------------------------------

# Presets whose model key is a placeholder for a checkpoint folder, and the VPM architecture the preset is sized
# for: post_train_svd.yaml says `policy: tiny_vpm  # replace with --vpm PATH` (an SVD-size VPP/VAMPO VPM).
PRESET_VPM = {("post-train", "svd"): "svd"}


def _post_train_policy(cfg: Any, preset: str, vpm_arg: str | None, notes: list[str]) -> tuple[nn.Module, str, Any]:
    """The policy post_train.build_policy would build, on the meta device; (policy, description, VPM source)."""
    placeholder = PRESET_VPM.get(("post-train", preset)) if cfg.policy == "tiny_vpm" and vpm_arg is None else None
    value = vpm_arg or placeholder or cfg.policy
    if value == "toy":
        from vampo.rl.toy import toy_policy

        with _meta():
            policy = toy_policy(cfg.toy.size_cfg(), seed=cfg.loop.seed)
        return policy, f"toy denoiser ({_count(_tensors(policy, buffers=False)):,} params)", None
    from vampo.models.assets import shipped_name

    if shipped_name(value) is not None:
        from vampo.models.assets import shipped_policy_dir
        from vampo.models.policy import vpm_dir

        src = _vpm_from_folder(vpm_dir(shipped_policy_dir(shipped_name(value))))
    else:
        src = _vpm_source("tiny" if value == "tiny_vpm" else value, "--vpm" if vpm_arg else "policy", "post-train")
    if placeholder:
        notes.append(f"preset {preset!r} sets policy: tiny_vpm as a placeholder for --vpm PATH; planned for the "
                     f"{placeholder} VPM it is sized for, as a converted VPP folder (its VAE and CLIP text model "
                     "travel with it); give --vpm to plan another")  # fmt: skip
        src = dataclasses.replace(src, clip_in_folder=True)
    # post_train.build_policy: a folder's VAE travels with it (a converted VPP folder has one); a fresh VPM has none
    if src.folder is not None:
        with_vae = cfg.grpo.reward == "pixel" or (src.folder / "vae").is_dir()
    else:
        with_vae = cfg.grpo.reward == "pixel" or placeholder is not None
    return _build_vpm(src, with_vae), src.description, src


def _plan_post_train(cfg: Any, preset: str, vpm_arg: str | None, notes: list[str]) -> MemoryPlan:
    from vampo.diffusion import get_ancestral_step, hybrid_sample, karras_sigmas
    from vampo.pipeline.post_train import STAGE
    from vampo.rewards import get_reward, latent_consistency
    from vampo.rl.losses import gaussian_mean_kl, grpo_loss
    from vampo.rl.rollout import chunked, expand_cond, resolve_stochastic_steps, rollout, slice_cond
    from vampo.rl.update import evaluate_step, sample_index

    loop, gc = cfg.loop, cfg.grpo
    loop.validate(STAGE)
    gc.validate(loop.batch_size, loop.grad_accum)
    if cfg.eval_size < 0:
        raise ValueError(f"post-train config key 'eval_size' must be >= 0, got {cfg.eval_size}")
    lora = getattr(cfg, "lora", None)
    if lora is not None:
        lora.validate(STAGE)
        if lora.rank and cfg.policy == "toy" and vpm_arg is None:
            raise ValueError("post-train config key 'lora.rank': LoRA adapts a VPM's UNet; policy=toy has none")
    b, g = loop.batch_size, gc.group_size
    n = b * g
    micro = gc.num_minibatches * loop.grad_accum  # GRPO._micro_batches: denoiser calls per rollout step
    m = b // micro  # conditions per update micro-batch = per rollout denoiser call (GRPO's rollout chunk)
    k = resolve_stochastic_steps(gc.stochastic_steps, gc.num_steps)
    tail_chunk = getattr(gc, "tail_chunk", 0) or None

    policy, description, src = _post_train_policy(cfg, preset, vpm_arg, notes)
    if src is None:
        t = cfg.toy
        shape, text_shape, text_module, text_desc = (t.frames, t.channels, t.size, t.size), (1, t.text_dim), None, ""
    else:
        text_module, text_desc = _text_encoder(policy, cfg.clip_path)
        c = policy.cfg.cond
        shape, text_shape = policy.latent_shape(), (c.text_tokens, c.text_dim)
    run = FakeRun()
    run.adopt(*[mod for mod in (policy, text_module) if mod is not None])
    if lora is not None and lora.rank:
        from vampo.models.lora import add_lora

        with run.active():
            add_lora(policy.unet, lora, loop.seed)  # the adapters are fake tensors too
    trainer = _trainer(loop, policy, None, "post-train")  # post_train: Trainer(cfg.loop, policy)
    trained = trainer.params
    label = "toy denoiser" if src is None else (f"LoRA rank {lora.rank} adapters" if lora and lora.rank else "UNet")
    model = f"{description}: latents {shape} (F, C, h, w), text {text_shape}"
    if src is not None:
        model = (f"{description}: UNet {_count(_tensors(policy.unet, buffers=False)):,} params, latents {shape} "
                 f"(F, C, h, w), text {text_shape}")  # fmt: skip

    # ---- resident rows
    rows, grads = _state_rows(trained, label, loop, *(_eight_bit(run, trainer, trained)))
    kl = f"grpo.kl_coef = {gc.kl_coef}: deepcopy of the whole policy, " + "{n} values"
    rows.append(_row("KL reference copy", _tensors(policy), kl) if gc.kl_coef > 0
                else _off("KL reference copy", "grpo.kl_coef = 0 (off)"))  # fmt: skip
    frozen = [("frozen: UNet base weights", getattr(policy, "unet", None), "under the LoRA adapters"),
              ("frozen: VAE", getattr(policy, "vae", None), "travels with the VPM folder"),
              ("frozen: text encoder", text_module, text_desc or "lang_emb token")]  # fmt: skip
    if not (lora is not None and lora.rank):
        frozen = frozen[1:]
    rows += _frozen_rows(frozen, trained)
    elems = math.prod(shape)
    cond_elems = math.prod(shape[1:]) + math.prod(text_shape)
    rows.append(Row("held-out batch (GRPO.evaluate)", "fp32", 4 * cfg.eval_size * (elems + cond_elems),
                    f"eval_size {cfg.eval_size} × (clip + first latent + text), on the device all run"))  # fmt: skip

    # ---- phases, on fake tensors
    sig = karras_sigmas(gc.num_steps, gc.sigma_min, gc.sigma_max, gc.rho).tolist()
    k_run = min(k, 2)  # steps ≥ 2 are alike (per sample); k > 2 is extrapolated linearly from k = 1 and 2
    reward_fn = get_reward(gc.reward)
    reward_kw: dict[str, Any] = {"l1_weight": gc.l1_weight, "cos_weight": gc.cos_weight}
    if gc.reward == "pixel":
        from vampo.models.vae import decode

        reward_kw.update(decode=lambda z: decode(policy.vae, z[None])[0], chunk=shape[0])  # post_train's
    phases: list[Phase] = []
    policy.eval()  # rollout and update run the denoiser in eval mode (GRPO.do_rollout, GRPO._optimise)
    with run.active():
        latents = torch.empty((b, *shape))
        cond = {"first_latent": torch.empty((b, *shape[1:])), "text": torch.empty((b, *text_shape))}

        def schedule(kk: int) -> Tensor:
            # kk stochastic steps, then at most two ODE steps into 0: from the second on, every tail step holds
            # what any other holds (the previous state, this step's calls and temporaries)
            tail = sig[kk + 1 : min(kk + 2, gc.num_steps)] + [0.0] if kk < gc.num_steps else []
            return _const(sig[: kk + 1] + tail)

        schedules = {kk: schedule(kk) for kk in {k_run, 1}}  # made before, as GRPO makes its schedule at start

        def do_rollout(kk: int):  # GRPO.do_rollout's call
            x_init = sig[0] * torch.randn(tuple(latents.shape))
            with torch.no_grad(), trainer.autocast():
                return rollout(policy, x_init, schedules[kk], cond, g, kk, None, share_first_step=gc.share_first_step,
                               eta=gc.eta, chunk=m, tail_chunk=tail_chunk)  # fmt: skip

        ro_m = run.measure(lambda: do_rollout(k_run))
        peak_ro, kept_ro, ro = ro_m.peak, ro_m.kept, ro_m.result
        if k > 2:
            per_step = kept_ro - run.measure(lambda: do_rollout(1)).kept
            peak_ro, kept_ro = peak_ro + (k - 2) * per_step, kept_ro + (k - 2) * per_step
        first_rows = m if gc.share_first_step else m * g
        tail = f", ODE tail {tail_chunk or n} of {n} clips per call" if k < gc.num_steps else ""
        later = (f", step 2 {m * g}" if k == 2 else f", steps 2..{k} {m * g}" if k > 2 else "") + (
            " clips per call" if k > 1 else "")  # fmt: skip
        phases.append(Phase("rollout (no grad)", f"first step {first_rows} clips per call{later}{tail}", peak_ro,
                            peak_ro, False))  # fmt: skip
        rows.append(Row("rollout buffers (until the update ends)", "fp32", kept_ro,
                        f"measured: states, samples, log-probs of {k} stochastic step(s) and the final clips of "
                        f"N = B·G = {n}"))  # fmt: skip

        def rewards() -> Tensor:  # GRPO.rewards
            return reward_fn(ro.sample.float(), latents.repeat_interleave(g, dim=0), **reward_kw).float()

        r_m = run.measure(rewards)
        phases.append(Phase(f"reward ({gc.reward})", f"{n} samples", r_m.peak, r_m.peak, False))
        adv = torch.zeros(r_m.result.shape)  # the values do not matter, only the shapes
        ref_means = {}
        if gc.kl_coef > 0:
            from vampo.rl.update import step_mean

            def reference() -> dict[int, Tensor]:  # GRPO._ref_means: μ_ref of every trained step, in one call each
                out = {}
                for i in range(k_run):
                    x = ro.xs[i]  # (B, ...) at a shared first step, else (N, ...)
                    c_i = cond if x.shape[0] == b else expand_cond(cond, g)
                    with torch.no_grad(), trainer.autocast():  # the reference has the policy's architecture
                        out[i] = step_mean(policy, x, ro.sigmas[i], ro.sigmas[i + 1], c_i, ro.eta).float()
                return out

            k_m = run.measure(reference)
            ref_means = k_m.result
            phases.append(Phase("KL reference means (no grad)", f"{k_run} step(s), all rows in one call", k_m.peak,
                                k_m.peak, False))  # fmt: skip
            rows.append(Row("KL reference means (until the update ends)", "fp32", k_m.kept,
                            "measured: μ_ref of each trained step"))  # fmt: skip
        trained_steps = [i for i in range(k) if float(get_ancestral_step(
            torch.tensor(sig[i]), torch.tensor(sig[i + 1]), gc.eta)[1]) > 0]  # σ_up > 0: Rollout.trained_steps
        micro_rows = torch.arange(m)
        for i in [j for j in trained_steps if j < k_run]:

            def update(i: int = i) -> None:  # one micro-batch and step of GRPO._optimise
                rows_i = sample_index(micro_rows, g)
                with trainer.autocast():
                    ev = evaluate_step(policy, ro, i, cond, micro_rows)
                loss = grpo_loss(ev.log_probs, ro.log_probs[rows_i, i], adv[rows_i], gc.clip_range)
                if ref_means:
                    ref = ref_means[i][micro_rows] if ev.shared else ref_means[i][rows_i]
                    loss = loss + gc.kl_coef * gaussian_mean_kl(ev.mean, ref, ro.stds[i]).mean()
                trainer.backward(loss / (len(trained_steps) * loop.grad_accum))

            u_m = run.measure(update, trained)
            rows_u = m if i == 0 and gc.share_first_step else m * g
            phases.append(_backward_phase(f"update, step {i + 1} (forward + backward)",
                                          f"micro-batch of {m} conditions: {rows_u} clips through the denoiser",
                                          u_m, grads.bytes, _accumulating(loop, len(trained_steps))))  # fmt: skip
        if cfg.eval_size > 0:
            held = latents[:1].expand(cfg.eval_size, *shape).contiguous()  # the held-out batch (a resident row)
            cond_e = expand_cond(slice_cond(cond, slice(0, 1)), cfg.eval_size)
            # its stochastic step(s), then one ODE step: its input is a state of its own, as in every later step
            eval_sigmas = _const(sig if k_run + 1 >= gc.num_steps else sig[: k_run + 1] + [sig[k_run + 1], 0.0])

            def evaluate() -> None:  # GRPO.evaluate's body, on a shortened schedule (the values are not read)
                x_init = sig[0] * torch.randn((cfg.eval_size, *shape))
                with torch.no_grad(), trainer.autocast():
                    pred = hybrid_sample(chunked(policy, tail_chunk), x_init, eval_sigmas, cond_e, k_run).sample
                pred = pred.float()
                (pred - held).abs().flatten(1).mean(dim=1)
                latent_consistency(pred, held, l1_weight=0.0, cos_weight=1.0)

            e_m = run.measure(evaluate)
            phases.append(Phase("held-out evaluation (no grad)", f"{cfg.eval_size} clips, {tail_chunk or cfg.eval_size}"
                                " per call", e_m.peak, e_m.peak, False))  # fmt: skip
        phases.append(_optimizer_phase(run, trainer, trained, grads.bytes))
        phases.append(_allreduce_phase(trained, grads.bytes))
    knobs = {"G (grpo.group_size)": g, "B (loop.batch_size)": b, "N = B·G": n,
             "micro-batch (B / (grpo.num_minibatches·loop.grad_accum))": m,
             "grpo.tail_chunk": tail_chunk or 0, "frames": shape[0], "latent": "×".join(map(str, shape[1:])),
             "loop.mixed_precision": loop.mixed_precision, "loop.gradient_checkpointing": loop.gradient_checkpointing,
             "grpo.share_first_step": gc.share_first_step, "stochastic steps": f"{k} of {gc.num_steps}",
             "eval_size": cfg.eval_size, "grpo.kl_coef": gc.kl_coef, "loop.ema_decay": loop.ema_decay,
             "loop.optimizer": getattr(loop, "optimizer", "adamw"),
             "lora.rank": lora.rank if lora is not None else "n/a"}  # fmt: skip
    return MemoryPlan("post-train", preset, model, knobs, rows, grads, phases, notes)


def _eight_bit(run: FakeRun, trainer: Any, trained: list[nn.Parameter]) -> tuple[int | None, str]:
    """(state bytes, detail) of an 8-bit optimizer, measured; (None, "") for torch's AdamW (counted instead)."""
    if getattr(trainer.loop, "optimizer", "adamw") == "adamw":
        return None, ""
    with run.active():
        return _optimizer_state_8bit(run, trainer.opt, trained)


# ---- pretrain-vpm --------------------------------------------------------------------------------------------------


def _plan_pretrain_vpm(cfg: Any, preset: str, vpm_arg: str | None, notes: list[str]) -> MemoryPlan:
    from vampo.diffusion import denoising_loss, hybrid_sample
    from vampo.pipeline.pretrain_vpm import drop_text

    loop = cfg.loop
    loop.validate("pretrain-vpm")
    if cfg.heldout < 0:
        raise ValueError(f"pretrain-vpm config key 'heldout' must be >= 0, got {cfg.heldout}")
    src = _vpm_source(vpm_arg or cfg.init, "--vpm" if vpm_arg else "init", "pretrain-vpm")
    if cfg.vae is not None:
        from vampo.models.checkpoint import CONFIG, read_json
        from vampo.models.vae import vae_config_from_json

        vae_json = Path(cfg.vae) / CONFIG
        src = dataclasses.replace(src, cfg=dataclasses.replace(src.cfg, vae=vae_config_from_json(read_json(vae_json),
                                                                                               str(vae_json))))
    with_vae = cfg.vae is not None or src.folder is None or (src.folder / "vae").is_dir()  # build_vpm's rule
    vpm = _build_vpm(src, with_vae)
    text, text_desc = _text_encoder(vpm, cfg.clip_path)
    shape, c = vpm.latent_shape(), vpm.cfg.cond
    text_shape = (c.text_tokens, c.text_dim)
    run = FakeRun()
    run.adopt(vpm, text)
    trainer = _trainer(loop, vpm.unet, None, "pretrain-vpm")  # pretrain_vpm: Trainer(cfg.loop, vpm.unet)
    trained = trainer.params
    rows, grads = _state_rows(trained, "UNet", loop, *(_eight_bit(run, trainer, trained)))
    rows += _frozen_rows([("frozen: VAE", vpm.vae, "moved to the device with the VPM"),
                          ("frozen: text encoder", text, text_desc)], trained)  # fmt: skip
    model = f"{src.description}: UNet {_count(trained):,} params, latents {shape} (F, C, h, w), text {text_shape}"
    bsz = loop.batch_size
    phases = []
    vpm.unet.train()  # Trainer.fit trains the module it was given
    with run.active():

        def train_step() -> None:  # Trainer.supervised around pretrain_vpm's loss_fn, one micro-batch
            x0 = torch.empty((bsz, *shape))
            cond = {"first_latent": torch.empty((bsz, *shape[1:])), "text": torch.empty((bsz, *text_shape))}
            gen = torch.Generator(device=x0.device)
            with trainer.autocast():
                loss = denoising_loss(vpm, x0, drop_text(cond, cfg.text_dropout, gen), vpm.pre, generator=gen)
            trainer.backward(loss / loop.grad_accum)

        t_m = run.measure(train_step, trained)
        phases.append(_backward_phase("training micro-batch (forward + backward)", f"{bsz} clips", t_m, grads.bytes,
                                      _accumulating(loop)))  # fmt: skip
        if cfg.heldout > 0:

            n_eval = min(cfg.heldout, bsz)  # pretrain_vpm evaluates in chunks of the training batch

            def evaluate() -> Tensor:  # heldout_predictions: one ODE call per chunk of held-out windows
                x = c.sigma_max * torch.randn((n_eval, *shape))
                cond = {"first_latent": torch.empty((n_eval, *shape[1:])),
                        "text": torch.empty((n_eval, *text_shape))}  # fmt: skip
                with torch.no_grad():  # Trainer._evaluate: no autocast
                    return hybrid_sample(vpm, x, _const([c.sigma_max, 0.0]), cond, 0).sample

            vpm.unet.eval()
            e_m = run.measure(evaluate)
            vpm.unet.train()
            phases.append(Phase("held-out ODE evaluation (no grad, fp32)", f"{cfg.heldout} clips, {n_eval} per call",
                                e_m.peak, e_m.peak, False))  # fmt: skip
        phases.append(_optimizer_phase(run, trainer, trained, grads.bytes))
        phases.append(_allreduce_phase(trained, grads.bytes))
    knobs = {"B (loop.batch_size)": bsz, "loop.grad_accum": loop.grad_accum, "frames": shape[0],
             "latent": "×".join(map(str, shape[1:])), "loop.mixed_precision": loop.mixed_precision,
             "loop.gradient_checkpointing": loop.gradient_checkpointing, "heldout": cfg.heldout,
             "loop.ema_decay": loop.ema_decay, "loop.optimizer": getattr(loop, "optimizer", "adamw")}  # fmt: skip
    return MemoryPlan("pretrain-vpm", preset, model, knobs, rows, grads, phases, notes)


# ---- train-agm -----------------------------------------------------------------------------------------------------


def _plan_train_agm(cfg: Any, preset: str, vpm_arg: str | None, notes: list[str]) -> MemoryPlan:
    from vampo.models.checkpoint import read_meta_json
    from vampo.models.features import capture_features, feature_tokens, pool_features
    from vampo.models.policy import VAMPO_POLICY_JSON, VideoActionPolicy
    from vampo.models.presets import VPM_PRESETS, PolicyConfig, config_from_json, policy_preset
    from vampo.pipeline.train_agm import _Heads

    loop = cfg.loop
    loop.validate("train-agm")
    if cfg.heldout < 0:
        raise ValueError(f"train-agm config key 'heldout' must be >= 0, got {cfg.heldout}")
    init_dir = None
    if cfg.init is not None:
        from vampo.models.assets import policy_dir

        init_dir = policy_dir(cfg.init, "train-agm config key 'init'")
        meta_path = init_dir / VAMPO_POLICY_JSON
        pcfg = config_from_json(PolicyConfig, read_meta_json(meta_path, "policy"), str(meta_path), "policy.")
    else:
        pcfg = policy_preset(cfg.policy or "tiny")
    value = vpm_arg or cfg.vpm
    if value:
        src = _vpm_source(value, "--vpm" if vpm_arg else "vpm", "train-agm")
    else:  # the stage needs vpm=DIR; size the VPM preset whose feature width the policy reads
        fitting = [name for name, v in VPM_PRESETS.items() if v.feature_dim == pcfg.video_former.input_dim]
        if not fitting:
            raise ValueError(f"train-agm config key 'vpm' is empty and no VPM preset gives the policy's "
                             f"{pcfg.video_former.input_dim}-wide features; give --vpm PRESET|DIR")  # fmt: skip
        src = _VPMSource(VPM_PRESETS[fitting[0]], f"{fitting[0]} VPM preset", clip_in_folder=True)
        notes.append(f"'vpm' is empty in the preset: planned with the {fitting[0]} VPM (its feature width "
                     f"{pcfg.video_former.input_dim} is what the policy reads), with the VAE and text model a VPM "
                     "folder of it brings; give --vpm to plan another")  # fmt: skip
    vpm = _build_vpm(src, with_vae=True)  # VideoPredictionModel.from_pretrained(cfg.vpm) loads the VAE
    text, text_desc = _text_encoder(vpm, cfg.clip_path)
    goal = None
    if pcfg.goal == "openai_clip":
        from vampo.models.vpp.clip_text import OpenAICLIPText

        widths: dict[str, int] = {}
        folder = Path(cfg.goal_encoder) if cfg.goal_encoder else init_dir
        if folder is not None:
            from vampo.models.checkpoint import CONFIG, read_json
            from vampo.models.policy import GOAL_ENCODER, _goal_config

            widths = _goal_config(read_json(folder / GOAL_ENCODER / CONFIG), folder / GOAL_ENCODER / CONFIG)
        with _meta():
            goal = OpenAICLIPText(**widths)
    with _meta():
        policy = VideoActionPolicy(vpm, pcfg, text, goal)
    vpm.requires_grad_(False)  # train_agm: the VPM is frozen
    run = FakeRun()
    run.adopt(policy)
    # train_agm: Trainer(cfg.loop, _Heads(policy), policy.trainable_parameters())
    trainer = _trainer(loop, _Heads(policy), policy.trainable_parameters(), "train-agm")
    trained = trainer.params
    rows, grads = _state_rows(trained, "Video Former + AGM", loop, *(_eight_bit(run, trainer, trained)))
    rows += _frozen_rows([("frozen: VPM UNet", vpm.unet, "fp32, runs under fp16 autocast"),
                          ("frozen: VAE", vpm.vae, "loaded with the VPM folder"),
                          ("frozen: text encoder", text, text_desc),
                          ("frozen: goal encoder", goal, "VPP's OpenAI CLIP text tower")], trained)  # fmt: skip
    shape, c = vpm.latent_shape(pcfg.video_former.num_frames), vpm.cfg.cond
    cams = len(pcfg.cameras)
    side = vpm.cfg.feature_size // pcfg.feature_pool
    tokens = cams * side * side
    feat_shape = (pcfg.video_former.num_frames, tokens, vpm.cfg.feature_dim)
    if cfg.feature_cache:
        rows.append(_off("feature cache (host RAM, not GPU)", f"{math.prod(feat_shape) * 2 / 2**20:.1f} MiB fp16 per "
                         f"training window {feat_shape}, for every window of this rank"))  # fmt: skip
    unet_params = _count(_tensors(vpm.unet, buffers=False))
    model = (f"{pcfg.video_former.arch} heads ({_count(trained):,} trained params) on the {src.description} "
             f"(UNet {unet_params:,} params), features {feat_shape} per window")  # fmt: skip
    bsz = loop.batch_size
    phases = []
    policy.eval()
    policy.video_former.train()  # Trainer.fit trains _Heads (Video Former + AGM); the VPM stays in eval mode
    policy.agm.train()

    def features(rows_: int) -> Tensor:
        # camera_tokens → first_step, with the schedule's σ_0 as a constant: fp16 autocast on CUDA, early exit
        first = torch.empty((cams * rows_, *shape[1:]))
        cond = vpm.make_cond(first, torch.empty((cams * rows_, c.text_tokens, c.text_dim)))
        x = c.sigma_max * torch.randn((cams * rows_, *shape))
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.float16), capture_features(vpm, early_exit=True) as cap:
            vpm(x, _const([c.sigma_max]).expand(cams * rows_), cond)
        toks = feature_tokens(pool_features(cap.features.float(), pcfg.feature_pool))
        return torch.cat(toks.split(rows_, dim=0), dim=2)  # (B, F, n_cams·h·w, C)

    with run.active():
        f_m = run.measure(lambda: features(bsz))
        during = not cfg.feature_cache and _accumulating(loop)  # a later micro-batch's features meet the gradients
        where = "once at start-up (loop.batch_size windows per call)" if cfg.feature_cache else "every micro-batch"
        phases.append(Phase("first-step features (no grad, fp16)", f"{bsz} windows × {cams} cameras, {where}",
                            f_m.peak, f_m.peak + (grads.bytes if during else 0), during))  # fmt: skip

        def heads() -> None:  # Trainer.supervised around train_agm's loss_fn (features given), one micro-batch
            feats = torch.empty((bsz, *feat_shape))  # the features, .to(device).float()
            g_ = torch.empty((bsz, pcfg.agm.goal_dim))
            actions = torch.empty((bsz, pcfg.agm.chunk, pcfg.agm.action_dim))
            proprio = torch.empty((bsz, pcfg.agm.proprio_dim)) if policy.uses_proprio else None
            gen = torch.Generator(device=feats.device)
            with trainer.autocast():
                loss = policy.agm.loss(actions, policy.agm_cond(feats, g_, proprio), gen)
            trainer.backward(loss / loop.grad_accum)

        h_m = run.measure(heads, trained)
        phases.append(_backward_phase("heads micro-batch (forward + backward)", f"{bsz} windows' features", h_m,
                                      grads.bytes, _accumulating(loop)))  # fmt: skip
        if cfg.heldout > 0:

            n_eval = min(cfg.heldout, bsz)  # train_agm evaluates in chunks of the training batch

            def evaluate() -> None:  # heldout_action_mse: features, then the AGM's sampler (one of its steps)
                from vampo.diffusion import euler_sample

                feats = features(n_eval)
                g_ = torch.empty((n_eval, pcfg.agm.goal_dim))
                proprio = torch.empty((n_eval, pcfg.agm.proprio_dim)) if policy.uses_proprio else None
                with torch.no_grad():
                    agm_cond = policy.agm_cond(feats, g_, proprio)
                    a = torch.randn((n_eval, pcfg.agm.chunk, pcfg.agm.action_dim))
                    ctx = {"context": policy.agm.net.encode(agm_cond)}  # ActionGenerationModel._sample
                    euler_sample(policy.agm, a, _const([pcfg.agm.sigma_max, 0.0]), ctx)

            policy.video_former.eval()
            policy.agm.eval()
            e_m = run.measure(evaluate)
            phases.append(Phase("held-out action MSE (no grad)", f"{cfg.heldout} windows × {cams} cameras, {n_eval} "
                                "per call", e_m.peak, e_m.peak, False))  # fmt: skip
        phases.append(_optimizer_phase(run, trainer, trained, grads.bytes))
        phases.append(_allreduce_phase(trained, grads.bytes))
    knobs = {"B (loop.batch_size)": bsz, "loop.grad_accum": loop.grad_accum, "frames": shape[0],
             "feature tokens": f"{tokens} × {vpm.cfg.feature_dim}", "feature_cache": cfg.feature_cache,
             "loop.mixed_precision": loop.mixed_precision, "heldout": cfg.heldout, "loop.ema_decay": loop.ema_decay,
             "loop.optimizer": getattr(loop, "optimizer", "adamw")}  # fmt: skip
    return MemoryPlan("train-agm", preset, model, knobs, rows, grads, phases, notes)


# ---- entry point ---------------------------------------------------------------------------------------------------

_STAGES: dict[str, tuple[str, str, Callable[..., MemoryPlan]]] = {
    "post-train": ("vampo.pipeline.post_train", "PostTrainConfig", _plan_post_train),
    "pretrain-vpm": ("vampo.pipeline.pretrain_vpm", "PretrainVPMConfig", _plan_pretrain_vpm),
    "train-agm": ("vampo.pipeline.train_agm", "TrainAGMConfig", _plan_train_agm),
}


def plan_stage(stage: str, preset: str, overrides: list[str] | tuple[str, ...] = (),
               vpm: str | None = None) -> MemoryPlan:  # fmt: skip
    """The memory plan of `stage` (post-train | pretrain-vpm | train-agm) under `preset` + `overrides`.

    `vpm` (a VPM preset name or folder) replaces the stage's model source: post-train's `policy`, pretrain-vpm's
    `init`, train-agm's `vpm`.
    """
    import importlib

    if stage not in _STAGES:
        raise ValueError(f"vampo plan: unknown stage {stage!r}; plannable stages: {list(_STAGES)}")
    module, config, fn = _STAGES[stage]
    mod = importlib.import_module(module)
    t0 = time.perf_counter()
    cfg = load_config(getattr(mod, config), preset, list(overrides), stage=mod.STAGE)
    notes: list[str] = []
    with torch.random.fork_rng():  # model construction seeds the global RNG; leave the caller's as it was
        plan = fn(copy.deepcopy(cfg), Path(preset).stem if preset.endswith((".yaml", ".yml")) else preset, vpm, notes)
    plan.wall_s = time.perf_counter() - t0
    return plan
