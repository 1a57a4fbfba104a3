"""Every training stage under `torchrun --nproc_per_node 2` on CPU (gloo): the ranks end with equal weights, they
trained on different data and noise, and a run killed mid-way resumes to the weights of an uninterrupted one."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from vampo.models.checkpoint import read_state_dict
from vampo.train import read_metrics

ENTRY = Path(__file__).resolve().parents[1] / "torchrun_entry.py"
LOOP = ["loop.steps=4", "loop.batch_size=2", "loop.log_every=1", "loop.checkpoint_every=2", "loop.keep_checkpoints=2",
        "loop.device=cpu", "loop.tensorboard=false", "loop.progress=false", "loop.threads=1"]  # fmt: skip


def _args(stage: str, root: Path) -> tuple[list[str], str]:
    """(CLI arguments after --out, the folder of the model the stage saves)."""
    if stage == "pretrain-vpm":
        return [f"init={root / 'vpm'}", f"latents={root / 'c'}", "heldout=2", "eval_steps=2", *LOOP], "vpm/unet"
    if stage == "train-agm":
        return [f"vpm={root / 'vpm'}", f"latents={root / 'c'}", "heldout=2", "save_vpm=false", *LOOP], "policy/agm"
    return ["--preset", "smoke", "toy.pretrain.steps=5", "toy.dataset_size=8", "eval_size=2", "grpo.group_size=2",
            "grpo.num_steps=3", *LOOP], "policy"  # fmt: skip


def _torchrun(stage: str, out: Path, args: list[str], kill_step: int | None = None, resume: bool = False):
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_PORT")}
    env["PYTHONPATH"] = os.pathsep.join([str(ENTRY.parent), env.get("PYTHONPATH", "")])
    if kill_step is not None:
        env["VAMPO_TEST_KILL_STEP"] = str(kill_step)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(ENTRY),
           stage, "--out", str(out), *(["--resume"] if resume else []), *args]  # fmt: skip
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)


def _weights(folder: Path) -> dict[str, torch.Tensor]:
    for name in ("diffusion_pytorch_model.safetensors", "model.safetensors", "policy.safetensors"):
        if (folder / name).is_file():
            return read_state_dict(folder, name)
    raise FileNotFoundError(folder)


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["pretrain-vpm", "train-agm", "post-train"])
def test_two_cpu_ranks_train_one_model_on_different_data_and_resume_exactly(stage, cache, tmp_path):
    args, saved = _args(stage, cache)
    straight = _torchrun(stage, tmp_path / "straight", args)
    assert straight.returncode == 0, straight.stderr[-3000:]
    rows = read_metrics(tmp_path / "straight" / "metrics.jsonl")
    final = rows[-1]
    assert final["world_size"] == 2 and final["param_sync_max_diff"] == 0.0  # one model on both ranks
    steps = [r for r in rows if "grad_norm" in r]
    assert len(steps) == 4
    for r in steps:  # each rank drew its own batch and noise
        if stage == "post-train":
            assert r["rank_keys"][0] != r["rank_keys"][1] and r["rank_noise_sum"][0] != r["rank_noise_sum"][1]
        else:
            assert r["rank_loss"][0] != r["rank_loss"][1]
    assert not [p for p in (tmp_path / "straight").iterdir() if p.name.startswith("rank")]  # only rank 0 wrote

    cut = _torchrun(stage, tmp_path / "cut", args, kill_step=4)
    assert cut.returncode != 0  # rank 0 died writing step 4's checkpoint
    assert not (tmp_path / "cut" / saved).exists()
    resumed = _torchrun(stage, tmp_path / "cut", args, resume=True)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    a, b = _weights(tmp_path / "straight" / saved), _weights(tmp_path / "cut" / saved)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
