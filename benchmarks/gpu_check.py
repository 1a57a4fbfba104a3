"""The paper-scale GPU check (issue 24): memory and time of post-training the SVD UNet, checked against `vampo plan`.

    python benchmarks/gpu_check.py              # one 80 GB GPU, < 8 minutes
    python benchmarks/gpu_check.py --cpu-smoke  # the same code path at tiny widths on the CPU (a minute)

On the GPU: the exact SVD UNet of the `svd` VPM preset with random weights (diffusers' init, made on the GPU), with
the SVD VAE and a CLIP ViT-B/32-size text model beside it as a converted VPP folder brings them; the post-train
`svd` preset (B = 8 conditions, G = 8, 16 frames, 32 × 32 latents, 20 steps, bf16 autocast, gradient checkpointing,
`grpo.tail_chunk`). For each of bf16, fp16 + GradScaler and LoRA (when the code has it), two `GRPO.iteration`s
through the training chassis (`Trainer`, as `vampo post-train` builds them) with the peak memory
(`torch.cuda.max_memory_allocated`, reset before each phase) and time of the rollout and of the update
(`GRPO._optimise`: recompute, backward, optimizer step), the gradient all-reduce (`average_gradients`: a no-op at
world size 1, timed as such, and its bucketed in-place path forced on a one-rank process group), and a 64-clip
held-out evaluation (`GRPO.evaluate`); `vampo plan`'s estimate for the same settings beside each. Then first-step
feature extraction with and without the early exit, and `predict_actions` of VPP's heads on that VPM through the
policy controller (`PolicyController.act`).

Every phase is guarded: an out-of-memory or any error is recorded in its entry and the others still run. Times are
wall-clock seconds after `torch.cuda.synchronize()`. On the CPU (`--cpu-smoke`) memory is the peak of live tensor
bytes (`vampo.pipeline.fake_memory.LiveBytes` on the real tensors), not an allocator's figure. Nothing is asserted;
the last line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import gc
import json
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vampo.config import config_to_dict, load_config
from vampo.models.presets import (
    SVD_VPM,
    VPP_POLICY,
    PolicyConfig,
    UNetConfig,
    VAEConfig,
    VideoFormerConfig,
    VPMConfig,
)

MiB = 2**20


# ---- sizes -------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Size:
    """What one run of the check builds and runs."""

    name: str
    vpm: VPMConfig
    policy: PolicyConfig
    clip: dict[str, int]  # CLIPTextConfig widths (vocab size, specials set from the tokenizer)
    goal: dict[str, int]  # OpenAICLIPText widths
    overrides: tuple[str, ...]  # on the post-train `svd` preset
    lora_rank: int
    envs: int  # predict_actions batch
    heldout: int


PAPER = Size(
    name="paper (SVD UNet, VPP heads)",
    vpm=SVD_VPM,
    policy=VPP_POLICY,
    clip={"hidden_size": 512, "intermediate_size": 2048, "num_hidden_layers": 12, "num_attention_heads": 8,
          "projection_dim": 512, "vocab_size": 49408},  # fmt: skip
    goal={"vocab_size": 49408, "context_length": 77, "width": 512, "heads": 8, "layers": 12, "embed_dim": 512},
    overrides=("loop.device=cuda",),
    lora_rank=16,
    envs=8,
    heldout=64,
)

_SMOKE_UNET = UNetConfig(
    block_out_channels=(32, 32, 32, 64),
    down_block_types=("CrossAttnDownBlockSpatioTemporal",) * 3 + ("DownBlockSpatioTemporal",),
    up_block_types=("UpBlockSpatioTemporal",) + ("CrossAttnUpBlockSpatioTemporal",) * 3,
    num_attention_heads=(1, 1, 1, 2),
    cross_attention_dim=64,
    num_frames=4,
)
SMOKE = Size(
    name="cpu smoke (SVD structure at tiny widths)",
    vpm=VPMConfig(
        unet=_SMOKE_UNET,
        vae=VAEConfig(kind="temporal", block_out_channels=(32, 32, 32, 32), layers_per_block=1, norm_num_groups=32,
                      sample_size=64, scaling_factor=0.18215),  # fmt: skip
        cond=dataclasses.replace(SVD_VPM.cond, text_dim=32, image_size=64, num_frames=4),
    ),
    policy=dataclasses.replace(
        VPP_POLICY,
        video_former=VideoFormerConfig(arch="vpp", input_dim=96, mlp_hidden_dim=32, dim=32, num_latents=2, num_frames=4,
                                       heads=2, latent_dim=32, depth=1),  # fmt: skip
        agm=dataclasses.replace(VPP_POLICY.agm, dim=32, encoder_layers=1, decoder_layers=1, num_obs_tokens=8,
                                goal_dim=16),  # fmt: skip
    ),
    clip={"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2,
          "projection_dim": 16, "vocab_size": 64},  # fmt: skip
    goal={"vocab_size": 64, "context_length": 77, "width": 32, "heads": 2, "layers": 1, "embed_dim": 16},
    overrides=("loop.device=cpu", "loop.batch_size=2", "grpo.group_size=2", "grpo.num_steps=4", "eval_size=4",
               "grpo.tail_chunk=2"),  # fmt: skip
    lora_rank=4,
    envs=2,
    heldout=4,
)


# ---- measuring ---------------------------------------------------------------------------------------------------


class Meter:
    """Time and peak memory of a block: CUDA allocator statistics on a GPU, live tensor bytes on the CPU."""

    def __init__(self, device: torch.device):
        self.cuda = device.type == "cuda"

    def sync(self) -> None:
        if self.cuda:
            torch.cuda.synchronize()

    @contextlib.contextmanager
    def __call__(self, out: dict[str, Any]) -> Iterator[None]:
        from vampo.pipeline.fake_memory import LiveBytes

        self.sync()
        tracker = None
        if self.cuda:
            start = torch.cuda.memory_allocated()
            torch.cuda.reset_peak_memory_stats()
        else:
            tracker = LiveBytes()
            tracker.__enter__()
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.sync()
            out["s"] = round(time.perf_counter() - t0, 4)
            if self.cuda:
                peak = torch.cuda.max_memory_allocated()
                out.update(start_mib=_mib(start), peak_mib=_mib(peak), above_start_mib=_mib(peak - start))
            else:
                tracker.__exit__(None, None, None)
                out["above_start_mib"] = _mib(tracker.peak)


def _mib(n: float) -> float:
    return round(n / MiB, 3)


def guarded(res: dict[str, Any], name: str, fn: Callable[[], Any]) -> Any:
    """res[name] = fn()'s dict, or the out-of-memory / error it raised (the check goes on either way)."""
    t0 = time.perf_counter()
    try:
        out = fn()
        res[name] = out
        return out
    except torch.cuda.OutOfMemoryError as e:
        res[name] = {"oom": True, "error": str(e).splitlines()[0], "after_s": round(time.perf_counter() - t0, 2)}
    except Exception as e:  # any failure of one phase is recorded, the others still run
        res[name] = {"error": f"{type(e).__name__}: {e}", "where": traceback.format_exc(limit=-3).splitlines()[-4:]}
    finally:
        _free()
        print(f"[gpu_check] {name}: {json.dumps(res.get(name))[:300]}", file=sys.stderr, flush=True)
    return None


def _free() -> None:
    gc.collect()
    if torch.cuda.is_available():
        torch.cuda.empty_cache()


# ---- the models --------------------------------------------------------------------------------------------------


def tokenizer(folder: Path) -> Any:
    """A CLIP BPE tokenizer over letters with CLIP's special tokens as the largest ids (random weights need no
    real vocabulary; OpenAI CLIP finds the end token as the largest id)."""
    from transformers import CLIPTokenizer

    letters = [chr(c) for c in range(ord("a"), ord("z") + 1)]
    vocab = {t: i for i, t in enumerate(letters + [c + "</w>" for c in letters])}
    vocab["<|startoftext|>"], vocab["<|endoftext|>"] = len(vocab), len(vocab) + 1
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    return CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt"), pad_token="<|endoftext|>")


def build_vpm(size: Size, device: torch.device, tmp: Path) -> Any:
    """The VPM with random weights made on `device` (diffusers' init): UNet, temporal VAE, CLIP text model."""
    from transformers import CLIPTextConfig, CLIPTextModelWithProjection

    from vampo.models.text import CLIPText
    from vampo.models.vae import build_vae
    from vampo.models.vpm import VideoPredictionModel, build_unet

    tok = tokenizer(tmp / "tokenizer")
    special = tok.convert_tokens_to_ids(["<|startoftext|>", "<|endoftext|>"])
    clip_cfg = CLIPTextConfig(**size.clip, max_position_embeddings=77, bos_token_id=special[0],
                              eos_token_id=special[1], pad_token_id=special[1])  # fmt: skip
    torch.manual_seed(0)
    with torch.device(device):
        unet, vae = build_unet(size.vpm.unet), build_vae(size.vpm.vae)
        text = CLIPText(CLIPTextModelWithProjection(clip_cfg), tok, size.vpm.cond.text_tokens)
    # .to: diffusers' AlphaBlender makes its 1-element mix factor with torch.Tensor([x]), which ignores the device
    return VideoPredictionModel(unet, size.vpm, vae, text).to(device)


def write_config_folder(vpm: Any, folder: Path) -> Path:
    """The VPM's config.json files (no weights): what `vampo plan --vpm DIR` reads to size it."""
    from vampo.models.checkpoint import META_FORMAT

    vpm.unet.save_config(str(folder / "unet"))
    vpm.vae.save_config(str(folder / "vae"))
    vpm.text_encoder.model.config.save_pretrained(str(folder / "text_encoder"))
    (folder / "vampo_vpm.json").write_text(json.dumps({"format": META_FORMAT, "cond": config_to_dict(vpm.cfg.cond)}))
    return folder


# ---- post-train --------------------------------------------------------------------------------------------------


def post_train(size: Size, vpm: Any, device: torch.device, meter: Meter, extra: list[str], folder: Path | None,
               lora: bool = False) -> dict[str, Any]:  # fmt: skip
    """Two GRPO iterations, the all-reduce and a held-out evaluation, each measured; the plan's estimate beside."""
    from vampo.pipeline.post_train import PostTrainConfig
    from vampo.rl.grpo import GRPO, Batch
    from vampo.train import Trainer
    from vampo.train import loop as loop_module
    from vampo.train.distributed import average_gradients

    overrides = [*size.overrides, *extra]
    cfg = load_config(PostTrainConfig, "svd", overrides, stage="post_train")
    out: dict[str, Any] = {"overrides": overrides}
    if lora:
        from vampo.models.lora import add_lora, lora_parameter_count

        add_lora(vpm.unet, cfg.lora, cfg.loop.seed)
        out["lora_params"] = lora_parameter_count(vpm.unet)
    trainer = Trainer(cfg.loop, vpm, desc="post-train")  # as post_train builds it (module = the policy)
    grpo = GRPO(vpm, cfg.grpo, trainer)
    out["trained_params"] = sum(p.numel() for p in trainer.params)
    b, shape, c = cfg.loop.batch_size, vpm.latent_shape(), vpm.cfg.cond
    g = torch.Generator(device=device).manual_seed(0)

    def batch(n: int) -> Batch:
        latents = torch.randn((n, *shape), generator=g, device=device)  # (n, F, C, h, w)
        text = torch.randn((n, c.text_tokens, c.text_dim), generator=g, device=device)  # CLIP tokens (n, 20, 512)
        return Batch(latents, {"first_latent": latents[:, 0], "text": text}, list(range(n)))

    train_batch, heldout = batch(b), batch(cfg.eval_size)
    phase: dict[str, Any] = {}
    rollout, optimise = grpo.do_rollout, grpo._optimise

    def measured(name: str, fn: Callable) -> Callable:
        def run(*args, **kwargs):
            phase[name] = {}
            with meter(phase[name]):
                return fn(*args, **kwargs)

        return run

    grpo.do_rollout, grpo._optimise = measured("rollout", rollout), measured("update", optimise)
    reduce_times: list[float] = []

    def timed_reduce(params, info, *args, **kwargs):  # the chassis' own call, timed (a no-op at world size 1)
        meter.sync()
        t0 = time.perf_counter()
        average_gradients(params, info, *args, **kwargs)
        meter.sync()
        reduce_times.append(time.perf_counter() - t0)

    loop_module.average_gradients = timed_reduce
    try:
        iterations = []
        for step in range(2):
            if meter.cuda:
                torch.cuda.synchronize()
                resident = torch.cuda.memory_allocated()
            phase.clear()
            m = grpo.iteration(step, train_batch)
            row = {k: phase.get(k) for k in ("rollout", "update")}  # no update when a reward was non-finite
            row.update(skipped=m.get("skipped"), first_ratio_dev=m.get("first_ratio_dev"),
                       grad_norm=m.get("grad_norm"))  # fmt: skip
            if meter.cuda:
                row["resident_mib"] = _mib(resident)
            iterations.append(row)
    finally:
        loop_module.average_gradients = average_gradients
        grpo.do_rollout, grpo._optimise = rollout, optimise
    out["iterations"] = iterations
    out["allreduce_world1"] = {"s": round(sum(reduce_times) / max(len(reduce_times), 1), 6), "calls": len(reduce_times),
                               "note": "average_gradients at world size 1: returns at once (no process group)"}
    # each of these guarded on its own: a failure keeps the iterations' figures above
    guarded(out, "allreduce_bucketed_1rank", lambda: _one_rank_allreduce(trainer.params, device, meter))

    def evaluate() -> dict[str, Any]:
        ev: dict[str, Any] = {"clips": cfg.eval_size}
        with meter(ev):
            ev["heldout_l1"] = grpo.evaluate(heldout, cfg.eval_seed)["heldout_l1"]
        return ev

    guarded(out, "eval", evaluate)
    if folder is not None:
        guarded(out, "plan", lambda: _plan(overrides, folder))
        if "error" not in out["plan"] and "error" not in out["eval"]:
            out["measured_vs_plan"] = _compare(out, meter)
    return out  # the trainer, its optimizer state and the GRPO step are freed with this frame


def _one_rank_allreduce(params: list, device: torch.device, meter: Meter) -> dict[str, Any]:
    """average_gradients' bucketed in-place path, forced on a one-rank process group (DistInfo world_size=2)."""
    import torch.distributed as dist

    from vampo.train.distributed import DistInfo, average_gradients

    for p in params:
        p.grad = torch.zeros_like(p)
    out: dict[str, Any] = {"note": "one-rank group: bucket packing, kernel launches and the in-place write-back, no "
                           "inter-GPU traffic (multi-GPU time is higher)"}  # fmt: skip
    with tempfile.TemporaryDirectory() as d:
        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(backend, init_method=f"file://{d}/store", rank=0, world_size=1)
        try:
            where = f"cuda:{torch.cuda.current_device()}" if device.type == "cuda" else "cpu"  # as init_distributed
            info = DistInfo(rank=0, world_size=2, device=where)  # enabled: the multi-rank code path
            average_gradients(params, info)  # warm-up (NCCL communicator set-up)
            with meter(out):
                average_gradients(params, info)
        finally:
            dist.destroy_process_group()
    for p in params:
        p.grad = None
    out["gradient_mib"] = _mib(sum(p.numel() * p.element_size() for p in params))
    return out


def _plan(overrides: list[str], folder: Path) -> dict[str, Any]:
    """`vampo plan`'s figures for the same settings (the same VPM architecture, read from its config folder)."""
    from vampo.pipeline.plan import plan_stage

    plan = plan_stage("post-train", "svd", [o for o in overrides if not o.startswith("loop.device")], vpm=str(folder))
    phases: dict[str, float] = {}
    for p in plan.phases:  # "update, step 2 (forward + backward)" → "update"; the largest of a kind
        key = p.name.split(" (")[0].split(",")[0]
        phases[key] = max(phases.get(key, 0.0), _mib(p.total))
    return {"resident_mib": _mib(plan.resident_bytes), "total_mib": _mib(plan.total_bytes), "phases_mib": phases,
            "peak_phase": plan.peak_phase.name, "wall_s": round(plan.wall_s, 1)}  # fmt: skip


def _compare(out: dict[str, Any], meter: Meter) -> dict[str, Any]:
    """Measured ÷ planned, per phase (above the memory at its start) and, on a GPU, for the whole peak."""
    plan, last = out["plan"], {k: v or {} for k, v in out["iterations"][-1].items()}
    ph = plan["phases_mib"]
    cmp = {}
    for name, planned in (("rollout", ph.get("rollout")), ("eval", ph.get("held-out evaluation"))):
        got = (last.get(name) or out.get(name) or {}).get("above_start_mib")
        if got is not None and planned:
            cmp[f"{name}_ratio"] = round(got / planned, 4)
    upd = max(ph.get("update", 0.0), ph.get("optimizer step", 0.0))
    if last["update"].get("above_start_mib") is not None and upd:
        cmp["update_ratio"] = round(last["update"]["above_start_mib"] / upd, 4)  # recompute+backward+optimizer
    if meter.cuda and last["update"]:
        peak = max(last["rollout"]["peak_mib"], last["update"]["peak_mib"], out["eval"]["peak_mib"])
        cmp["peak_mib"] = peak
        cmp["peak_ratio"] = round(peak / plan["total_mib"], 4)
        cmp["resident_ratio"] = round(last["resident_mib"] / plan["resident_mib"], 4)
    return cmp


# ---- features and the controller ---------------------------------------------------------------------------------


def features(size: Size, vpm: Any, device: torch.device, meter: Meter) -> dict[str, Any]:
    """First-step features of B windows × 2 cameras: the whole UNet call vs the early exit after up_blocks[1]."""
    from vampo.models.features import first_step

    n, c = 2 * size.envs, vpm.cfg.cond
    g = torch.Generator(device=device).manual_seed(0)
    cond = {"first_latent": torch.randn((n, *vpm.latent_shape()[1:]), generator=g, device=device),
            "text": torch.randn((n, c.text_tokens, c.text_dim), generator=g, device=device)}  # fmt: skip
    out: dict[str, Any] = {"clips": n}
    with torch.no_grad():
        for name, early in (("full", False), ("early_exit", True)):
            first_step(vpm, cond, g, features_only=early)  # warm-up
            out[name] = {}
            with meter(out[name]):
                feats = first_step(vpm, cond, g, features_only=early).features
            out[name]["shape"] = list(feats.shape)
    out["speedup"] = round(out["full"]["s"] / max(out["early_exit"]["s"], 1e-9), 3)
    return out


def predict_actions(size: Size, vpm: Any, device: torch.device, meter: Meter) -> dict[str, Any]:
    """VPP's heads on the VPM through `PolicyController.act` for `envs` environments (frames in, chunks out)."""
    from vampo.eval.controller import PolicyController
    from vampo.models.policy import VideoActionPolicy
    from vampo.models.vpp.clip_text import OpenAICLIPText

    torch.manual_seed(1)
    with torch.device(device):
        goal = OpenAICLIPText(**size.goal)
    policy = VideoActionPolicy(vpm, size.policy, vpm.text_encoder, goal).to(device).eval()
    n = size.envs
    ctl = PolicyController(policy, n, None, policy.cfg.cameras, instruction=lambda t: t, seed=0)
    rng = np.random.default_rng(0)
    obs = {"rgb_static": rng.integers(0, 255, (n, 200, 200, 3), dtype=np.uint8),
           "rgb_gripper": rng.integers(0, 255, (n, 84, 84, 3), dtype=np.uint8)}  # CALVIN's camera sizes
    mask = np.ones(n, dtype=bool)
    ctl.begin({}, ["open the drawer"] * n, mask)
    ctl.act(obs, {}, mask)  # warm-up
    out: dict[str, Any] = {"envs": n, "policy_device": str(ctl.generator.device)}
    with meter(out):
        chunk = ctl.act(obs, {}, mask)
    out.update(chunk_shape=list(chunk.shape), finite=bool(np.isfinite(chunk).all()))
    return out


# ---- main --------------------------------------------------------------------------------------------------------


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cpu-smoke", action="store_true", help="tiny widths on the CPU: the same code path, end to end")
    ap.add_argument("--no-plan", action="store_true", help="skip the `vampo plan` comparison (its CPU minutes)")
    args = ap.parse_args()
    t_start = time.perf_counter()
    size = SMOKE if args.cpu_smoke else PAPER
    res: dict[str, Any] = {"benchmark": "gpu_check", "size": size.name, "torch": torch.__version__}
    if not args.cpu_smoke and not torch.cuda.is_available():
        res["error"] = "no CUDA device: run on a GPU, or pass --cpu-smoke"
        print(json.dumps(res))
        return
    device = torch.device("cpu" if args.cpu_smoke else "cuda")
    if device.type == "cuda":
        res["device"] = torch.cuda.get_device_name(0)
        res["gpu_total_mib"] = _mib(torch.cuda.get_device_properties(0).total_memory)
    else:
        torch.set_num_threads(1)  # a shared 2-core machine: one thread, no OpenMP stalls
    import diffusers

    res["diffusers"] = diffusers.__version__
    meter = Meter(device)
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        held: dict[str, Any] = {}
        if guarded(res, "build", lambda: _build(size, device, tmp, meter, held)) is None:
            res["wall_s"] = round(time.perf_counter() - t_start, 1)
            print(json.dumps(res))
            return
        vpm, folder = held["vpm"], None if args.no_plan else held["folder"]
        guarded(res, "post_train_bf16", lambda: post_train(size, vpm, device, meter, ["loop.mixed_precision=bf16"],
                                                           folder))  # fmt: skip
        guarded(res, "post_train_fp16", lambda: post_train(size, vpm, device, meter, ["loop.mixed_precision=fp16"],
                                                           folder))  # fmt: skip
        guarded(res, "features", lambda: features(size, vpm, device, meter))
        guarded(res, "predict_actions", lambda: predict_actions(size, vpm, device, meter))
        from vampo.pipeline.post_train import PostTrainConfig

        if any(f.name == "lora" for f in dataclasses.fields(PostTrainConfig)):  # last: it wraps the UNet's layers
            guarded(res, "post_train_lora", lambda: post_train(size, vpm, device, meter, [
                "loop.mixed_precision=bf16", f"lora.rank={size.lora_rank}"], folder, lora=True))  # fmt: skip
        else:
            res["post_train_lora"] = "not implemented"
    res["wall_s"] = round(time.perf_counter() - t_start, 1)
    print(json.dumps(res))


def _build(size: Size, device: torch.device, tmp: Path, meter: Meter, held: dict[str, Any]) -> dict[str, Any]:
    """The VPM (into `held`, with its config folder) and what it is: parameter counts, build time and memory."""
    out: dict[str, Any] = {}
    with meter(out):
        vpm = build_vpm(size, device, tmp)
    held.update(vpm=vpm, folder=write_config_folder(vpm, tmp / "vpm"))
    out.update(unet_params=sum(p.numel() for p in vpm.unet.parameters()),
               vae_params=sum(p.numel() for p in vpm.vae.parameters()),
               text_params=sum(p.numel() for p in vpm.text_encoder.parameters()), latent_shape=list(vpm.latent_shape()))
    return out


if __name__ == "__main__":
    main()
