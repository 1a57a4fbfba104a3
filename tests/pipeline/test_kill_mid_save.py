"""Every training stage survives a kill in the middle of writing a checkpoint: the torn checkpoint is never
taken, `--resume` continues from the last complete one, and the result equals an uninterrupted run."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from vampo.models.checkpoint import read_state_dict
from vampo.models.synthetic import SyntheticWindows
from vampo.train import LoopConfig
from vampo.train import checkpoint as ckpt_mod
from vampo.train.checkpoint import complete_checkpoints

LOOP = dict(steps=4, batch_size=2, log_every=1, checkpoint_every=2, keep_checkpoints=2, device="cpu",
            tensorboard=False, progress=False, threads=1)  # fmt: skip


class Killed(BaseException):
    """A kill mid-save (BaseException, so that no `except Exception` in the stage swallows it)."""


@pytest.fixture
def die_in_second_checkpoint(monkeypatch):
    """Make the 2nd file of the step-4 checkpoint kill the process (step 2's checkpoint is complete by then)."""
    real = ckpt_mod.save_file
    seen = {"n": 0}

    def save(tensors, path):
        if ".tmp_step_00000004" in str(path):
            seen["n"] += 1
            if seen["n"] == 2:
                raise Killed(path)
        real(tensors, path)

    monkeypatch.setattr(ckpt_mod, "save_file", save)
    return lambda: monkeypatch.setattr(ckpt_mod, "save_file", real)


def _stage(name: str, root: Path):
    """(run(out, resume), the folder of the model the stage saves) for one stage at toy size."""
    if name == "train-vae":
        from vampo.pipeline.train_vae import TrainVAEConfig, train_vae

        cfg = TrainVAEConfig(loop=LoopConfig(**LOOP, lr=1e-3), scale_samples=4)
        data = SyntheticWindows(n=6, num_frames=1, size=64)
        return (lambda out, resume: train_vae(cfg, out, resume=resume, dataset=data)), "vae"
    if name == "pretrain-vpm":
        from vampo.pipeline.pretrain_vpm import PretrainVPMConfig, pretrain_vpm

        cfg = PretrainVPMConfig(init=str(root / "vpm"), latents=str(root / "c"), heldout=2, eval_steps=2,
                                loop=LoopConfig(**LOOP))  # fmt: skip
        return (lambda out, resume: pretrain_vpm(cfg, out, resume=resume)), "vpm/unet"
    if name == "train-agm":
        from vampo.pipeline.train_agm import TrainAGMConfig, train_agm

        cfg = TrainAGMConfig(vpm=str(root / "vpm"), latents=str(root / "c"), heldout=2, save_vpm=False,
                             loop=LoopConfig(**LOOP))  # fmt: skip
        return (lambda out, resume: train_agm(cfg, out, resume=resume, progress=False)), "policy/agm"
    from vampo.pipeline.post_train import PostTrainConfig, ToyConfig, post_train

    if name == "post-train-lora":  # the tiny VPM with rank-4 adapters (the saved VPM has them merged)
        from vampo.models.lora import LoRAConfig

        cfg = PostTrainConfig(policy=str(root / "vpm"), latents=str(root / "c"), eval_size=2,
                              lora=LoRAConfig(rank=4), loop=LoopConfig(**{**LOOP, "lr": 1e-3}))  # fmt: skip
        cfg.grpo.group_size, cfg.grpo.num_steps, cfg.grpo.sigma_max = 2, 3, 80.0
        return (lambda out, resume: post_train(cfg, out, resume=resume)), "policy/unet"
    warm = LoopConfig(steps=5, progress=False, tensorboard=False)
    cfg = PostTrainConfig(eval_size=2, toy=ToyConfig(dataset_size=8, pretrain=warm),
                          loop=LoopConfig(**{**LOOP, "log_every": 1}, eval_every=2, eval_at_start=True))  # fmt: skip
    cfg.grpo.group_size, cfg.grpo.num_steps, cfg.grpo.sigma_max = 2, 3, 80.0
    return (lambda out, resume: post_train(cfg, out, resume=resume)), "policy"


def _weights(folder: Path) -> dict[str, torch.Tensor]:
    for name in ("diffusion_pytorch_model.safetensors", "model.safetensors", "policy.safetensors"):
        if (folder / name).is_file():
            return read_state_dict(folder, name)
    raise FileNotFoundError(folder)


@pytest.mark.parametrize("stage", ["train-vae", "pretrain-vpm", "train-agm", "post-train", "post-train-lora"])
def test_a_kill_mid_save_then_resume_equals_an_uninterrupted_run(stage, cache, tmp_path, die_in_second_checkpoint):
    run, saved = _stage(stage, cache)
    restore = die_in_second_checkpoint
    with pytest.raises(Killed):
        run(tmp_path / "cut", False)
    restore()
    assert [p.name for p in complete_checkpoints(tmp_path / "cut")] == ["step_00000002"]  # the torn one is unseen
    run(tmp_path / "cut", True)
    run(tmp_path / "straight", False)
    a, b = _weights(tmp_path / "straight" / saved), _weights(tmp_path / "cut" / saved)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
