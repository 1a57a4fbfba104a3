"""`vampo plan`: exact resident counts, measured activations that follow the knobs, and the CLI's contract."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from torch import nn

from vampo.config import config_to_dict, load_config
from vampo.models.presets import SVD_VPM, ConditioningConfig, UNetConfig, VPMConfig
from vampo.pipeline.fake_memory import FakeRun, LiveBytes
from vampo.pipeline.plan import STAGE_NAMES, GiB, MemoryPlan, plan_stage

# A 2-level SVD UNet (0.8 M parameters): the structure of the real one at a size whose fake run takes a second.
MICRO_UNET = UNetConfig(
    block_out_channels=(32, 32),
    down_block_types=("CrossAttnDownBlockSpatioTemporal", "DownBlockSpatioTemporal"),
    up_block_types=("UpBlockSpatioTemporal", "CrossAttnUpBlockSpatioTemporal"),
    num_attention_heads=(1, 1),
    num_frames=4,
)
MICRO_COND = ConditioningConfig(image_size=64, num_frames=4)  # SVD's VAE (÷8): 8 × 8 latents


@pytest.fixture(scope="module")
def micro_vpm(tmp_path_factory) -> Path:
    """A VPM folder holding configs only (unet/config.json, vampo_vpm.json): all a plan reads."""
    from vampo.models.vpm import build_unet

    out = tmp_path_factory.mktemp("micro_vpm")
    with torch.device("meta"):
        build_unet(MICRO_UNET).save_config(str(out / "unet"))
    (out / "vampo_vpm.json").write_text(json.dumps({"format": 1, "cond": config_to_dict(MICRO_COND)}))
    return out


def _row(plan: MemoryPlan, prefix: str):
    return next(r for r in plan.resident if r.name.startswith(prefix))


def _phase(plan: MemoryPlan, prefix: str):
    return next(p for p in plan.phases if p.name.startswith(prefix))


# ---- the measuring machinery ------------------------------------------------------------------------------------


@pytest.mark.parametrize("fake", [False, True])
def test_live_bytes_counts_each_storage_once_until_it_dies(fake):
    run = FakeRun()

    def body():
        a = torch.empty(1000)  # 4000 B
        b = a * 2  # 4000 B more
        b.view(10, 100).add_(1)  # a view and an in-place op: nothing new
        del a
        c = b.to(torch.float16)  # 2000 B, while b (4000) lives: 6000 live, peak stays 8000
        return b, c

    tracker = LiveBytes()
    with run.active() if fake else torch.no_grad(), tracker:
        kept = body()
    assert (tracker.peak, tracker.live) == (8000, 6000)
    del kept
    assert tracker.live == 0


def test_adopt_keeps_every_name_shape_dtype_and_tie():
    with torch.device("meta"):
        m = nn.Sequential(nn.Linear(4, 8), nn.BatchNorm1d(8), nn.Linear(8, 4))
    m[2].weight = nn.Parameter(torch.empty(4, 8, device="meta"))
    m.tied = m[0]  # the same module twice: its tensors once
    before = [(n, tuple(t.shape), t.dtype, t.requires_grad) for n, t in [*m.named_parameters(), *m.named_buffers()]]
    FakeRun().adopt(m, m[0])
    after = [(n, tuple(t.shape), t.dtype, t.requires_grad) for n, t in [*m.named_parameters(), *m.named_buffers()]]
    assert after == before
    assert m.tied.weight is m[0].weight and m[0].weight.device.type == "cpu"


# ---- resident rows: exact counts ----------------------------------------------------------------------------------


def test_resident_rows_are_parameter_counts_times_bytes_of_the_built_model():
    from vampo.pipeline.post_train import PostTrainConfig
    from vampo.rl.toy import toy_policy

    plan = plan_stage("post-train", "smoke", ["loop.ema_decay=0.5"])
    cfg = load_config(PostTrainConfig, "smoke", stage="post_train")
    n = sum(p.numel() for p in toy_policy(cfg.toy.size_cfg()).parameters())  # really built, on the CPU
    assert _row(plan, "weights").bytes == 4 * n
    assert plan.gradients.bytes == 4 * n
    assert _row(plan, "AdamW").bytes == 2 * 4 * n
    assert _row(plan, "EMA").bytes == 4 * n
    assert _row(plan, "KL reference").bytes == 0
    assert plan.total_bytes == plan.resident_bytes + max(p.total for p in plan.phases)


def test_svd_unet_is_the_svd_img2vid_unet():
    from vampo.pipeline.plan import _post_train_policy, _state_rows
    from vampo.pipeline.post_train import PostTrainConfig

    cfg = load_config(PostTrainConfig, "svd", stage="post_train")
    notes: list[str] = []
    policy, _, _ = _post_train_policy(cfg, "svd", None, notes)  # what the svd table is built from
    unet = [p for p in policy.unet.parameters()]
    assert sum(p.numel() for p in unet) == 1_524_623_082  # SVD img2vid's UNet
    # on the meta device, bar diffusers' 1-element AlphaBlender mix factors (its torch.Tensor([x]) ignores it)
    assert all(p.device.type == "meta" or p.numel() == 1 for p in policy.parameters())
    rows, grads = _state_rows(unet, "UNet", cfg.loop)
    assert rows[0].bytes == grads.bytes == 4 * 1_524_623_082 and rows[1].bytes == 8 * 1_524_623_082
    assert notes and "placeholder" in notes[0]


# ---- activations: measured, and they follow the knobs --------------------------------------------------------------


def test_activations_grow_with_group_size_and_batch():
    small = plan_stage("post-train", "smoke", ["grpo.group_size=2", "loop.batch_size=2"])
    big = plan_stage("post-train", "smoke", ["grpo.group_size=4", "loop.batch_size=4"])
    for name in ("rollout", "update", "reward"):
        assert _phase(big, name).bytes > _phase(small, name).bytes > 0, name
    assert _phase(big, "held-out").bytes == _phase(small, "held-out").bytes > 0  # eval_size clips, whatever G·B
    assert _row(big, "rollout buffers").bytes > _row(small, "rollout buffers").bytes > 0


def test_gradient_checkpointing_shrinks_the_training_step(micro_vpm):
    from vampo.models.vpm import build_unet

    args = ["heldout=0", "loop.batch_size=2"]
    off = plan_stage("pretrain-vpm", "smoke", [*args, "loop.gradient_checkpointing=false"], vpm=str(micro_vpm))
    on = plan_stage("pretrain-vpm", "smoke", [*args, "loop.gradient_checkpointing=true"], vpm=str(micro_vpm))
    assert 0 < _phase(on, "training").bytes < _phase(off, "training").bytes
    n = sum(p.numel() for p in build_unet(MICRO_UNET).parameters())  # the folder's UNet, built for real
    assert _row(on, "weights").bytes == 4 * n == _row(off, "weights").bytes


def test_plan_measures_what_the_grpo_step_allocates(micro_vpm):
    """The plan's fake rollout (a shortened schedule, on fake tensors) and update equal GRPO's, run for real."""
    from vampo.models.vpm import VideoPredictionModel, build_unet
    from vampo.pipeline.post_train import PostTrainConfig
    from vampo.rl.grpo import GRPO, Batch
    from vampo.train import Trainer

    over = ["grpo.group_size=2", "loop.batch_size=2", "grpo.num_steps=4", "eval_size=3", "loop.device=cpu"]
    plan = plan_stage("post-train", "smoke", over, vpm=str(micro_vpm))
    cfg = load_config(PostTrainConfig, "smoke", over, stage="post_train")
    torch.manual_seed(0)
    policy = VideoPredictionModel(build_unet(MICRO_UNET), VPMConfig(unet=MICRO_UNET, vae=SVD_VPM.vae, cond=MICRO_COND))
    grpo = GRPO(policy, cfg.grpo, Trainer(cfg.loop, policy))
    shape = policy.latent_shape()
    batch = Batch(torch.randn(2, *shape), {"first_latent": torch.randn(2, *shape[1:]), "text": torch.randn(2, 1, 384)},
                  [0, 1])  # fmt: skip
    tracker = LiveBytes()
    with tracker:
        ro = grpo.do_rollout(batch, grpo.generator(0))
    # equal up to a few 0-d tensors (fake mode evaluates the schedule's checks on constants of its own); one clip's
    # latents here are 4 KiB, so any tensor the plan missed or invented would show
    assert abs(tracker.peak - _phase(plan, "rollout").bytes) <= 256
    assert abs(tracker.live - _row(plan, "rollout buffers").bytes) <= 256

    def no_step(loss: float) -> dict[str, float]:  # the update's forward/backward only: the plan's optimizer
        for p in grpo.trainer.params:  # step is CUDA's foreach AdamW, the CPU's differs
            p.grad = None
        return {"grad_norm": 0.0, "skipped": 0.0}

    grpo.trainer.optimizer_step = no_step
    tracker = LiveBytes()
    with tracker:
        grpo._optimise(ro, batch, torch.zeros(4))
    update = _phase(plan, "update")
    assert update.with_gradients and abs(tracker.peak - update.total) <= 1024
    held = torch.randn(3, *shape)
    heldout = Batch(held, {"first_latent": held[:, 0], "text": torch.randn(3, 1, 384)}, [0, 1, 2])
    tracker = LiveBytes()
    with tracker, torch.no_grad():
        grpo.evaluate(heldout, 0)
    assert abs(tracker.peak - _phase(plan, "held-out").bytes) <= 256


def test_lora_trains_the_adapters_and_freezes_the_unet(micro_vpm):
    from vampo.pipeline.post_train import PostTrainConfig

    if not any(f.name == "lora" for f in dataclasses.fields(PostTrainConfig)):
        pytest.skip("post-train has no lora knob")
    from vampo.models.lora import LoRAConfig, add_lora, lora_parameter_count
    from vampo.models.vpm import build_unet

    over = ["lora.rank=4", "grpo.group_size=2", "loop.batch_size=1", "grpo.num_steps=2", "eval_size=0"]
    plan = plan_stage("post-train", "smoke", over, vpm=str(micro_vpm))
    unet = build_unet(MICRO_UNET)
    n_base = sum(p.numel() for p in unet.parameters())
    add_lora(unet, LoRAConfig(rank=4))
    n_lora = lora_parameter_count(unet)
    assert _row(plan, "weights").bytes == plan.gradients.bytes == 4 * n_lora
    assert _row(plan, "frozen: UNet base").bytes == 4 * n_base
    assert plan.knobs["lora.rank"] == 4


# ---- the command line --------------------------------------------------------------------------------------------


def test_cli_json_and_table(capsys):
    from vampo.cli import main

    assert main(["plan", "--stage", "post-train", "--preset", "smoke", "--json", "grpo.group_size=2"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1
    out = json.loads(lines[0])
    assert out["stage"] == "post-train" and out["knobs"]["G (grpo.group_size)"] == 2
    assert out["total_bytes"] == sum(r["bytes"] for r in out["resident"]) + max(p["total"] for p in out["phases"])
    assert set(out["fits"]) == {"80 GB", "40 GB", "24 GB"} and out["fits"]["80 GB"] == "fits"
    assert main(["plan", "--stage", "post-train", "--preset", "smoke"]) == 0
    table = capsys.readouterr().out
    assert "peak per rank" in table and "AdamW exp_avg" in table
    assert out["total_gib"] == round(out["total_bytes"] / GiB, 3)


def test_cli_bad_key_is_one_error_naming_it(capsys):
    from vampo.cli import main

    assert main(["plan", "--stage", "post-train", "--preset", "smoke", "grpo.group_sise=4"]) == 2
    err = capsys.readouterr().err
    assert "grpo.group_sise" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert main(["plan", "--stage", "pretrain-vpm", "--preset", "smoke", "--vpm", "/no/such/vpm"]) == 2
    assert "/no/such/vpm" in capsys.readouterr().err


def test_cli_lists_the_plannable_stages():
    from vampo.cli.commands import PLAN_STAGES

    assert PLAN_STAGES == STAGE_NAMES
