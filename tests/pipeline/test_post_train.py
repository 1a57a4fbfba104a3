"""`vampo post-train` end to end on the toy model: run folder, resume, errors (torchrun: test_torchrun_stages.py)."""

import json
from pathlib import Path

import pytest
import torch

from vampo.cli import main
from vampo.train import latest_checkpoint, read_metrics

FAST = ["toy.pretrain.steps=10", "loop.progress=false", "eval_size=4"]


def _run(out: Path, *extra: str) -> int:
    return main(["post-train", "--preset", "smoke", "--out", str(out), *FAST, *extra])


def _strip(rows):
    drop = ("time", "items_per_s")  # wall-clock figures
    return [{k: v for k, v in r.items() if k not in drop and not k.startswith("time_")} for r in rows]


def test_smoke_run_writes_the_run_folder(tmp_path):
    out = tmp_path / "run"
    assert _run(out, "loop.steps=3") == 0
    for name in ("config.yaml", "metrics.jsonl", "summary.json", "reward.png", "heldout_l1.png"):
        assert (out / name).is_file(), name
    ck = latest_checkpoint(out)
    assert ck.name == "step_00000003" and (ck / "model.safetensors").is_file()
    assert (ck / "optimizer.safetensors").is_file() and (ck / "state.json").is_file()
    assert (out / "policy" / "policy.safetensors").is_file()
    rows = read_metrics(out / "metrics.jsonl")
    train = [r for r in rows if "reward_mean" in r]
    assert [r["step"] for r in train] == [1, 2, 3]
    assert all(r["first_ratio_dev"] == 0.0 for r in train)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["iterations"] == 3 and "ci95_low" in summary["heldout_l1_change"]


def test_resume_continues_the_exact_run(tmp_path):
    assert _run(tmp_path / "full", "loop.steps=4") == 0
    assert _run(tmp_path / "cut", "loop.steps=2") == 0
    assert _run(tmp_path / "cut", "loop.steps=4", "--resume") == 0
    full = _strip(read_metrics(tmp_path / "full" / "metrics.jsonl"))
    cut = _strip(read_metrics(tmp_path / "cut" / "metrics.jsonl"))
    assert cut == full


def test_no_share_first_step_flag_and_bad_keys(tmp_path, capsys):
    assert _run(tmp_path / "ps", "loop.steps=1", "--no-share-first-step") == 0
    assert "share_first_step: false" in (tmp_path / "ps" / "config.yaml").read_text()
    assert _run(tmp_path / "bad", "grpo.bogus=1") == 2
    assert "grpo.bogus" in capsys.readouterr().err
    assert _run(tmp_path / "bad2", "grpo.num_minibatches=3") == 2
    assert "grpo.num_minibatches" in capsys.readouterr().err


@pytest.mark.parametrize("preset", ["smoke", "toy", "full", "svd"])
def test_presets_load_and_validate(preset):
    from vampo.config import load_config
    from vampo.pipeline.post_train import STAGE, PostTrainConfig

    cfg = load_config(PostTrainConfig, preset, stage=STAGE)
    cfg.loop.validate()
    cfg.grpo.validate(cfg.loop.batch_size, cfg.loop.grad_accum)
    assert (cfg.policy == "toy") == (preset in ("smoke", "toy"))  # a preset's name says what it trains
    if preset == "svd":  # paper Table S2 / reference settings
        g, lp = cfg.grpo, cfg.loop
        assert (g.group_size, lp.batch_size, g.clip_range, lp.lr, g.num_steps, g.stochastic_steps) == (8, 8, 0.2, 1e-6,
                                                                                                       20, 1)


def test_post_train_reads_a_latent_cache(tmp_path):
    latents_mod = pytest.importorskip("vampo.data.latents")
    g = torch.Generator().manual_seed(0)
    windows = [
        {
            "rgb_static": torch.randint(0, 256, (4, 8, 8, 3), generator=g, dtype=torch.uint8),  # (F, H, W, 3)
            "lang_emb": torch.randn(16, generator=g),
            "actions": torch.zeros(2, 7),
            "robot_obs": torch.zeros(15),
            "task": f"task_{i % 2}",
            "lang": "do it",
        }
        for i in range(12)
    ]

    def encode(frames):  # uint8 (N, F, H, W, 3) → (N, F, 2, 8, 8): a stand-in "VAE" with toy latent sizes
        return frames[..., :2].permute(0, 1, 4, 2, 3).float() / 255 - 0.5

    cache = latents_mod.encode_windows(windows, encode, tmp_path / "cache", shard_size=5, gripper=False)
    out = tmp_path / "run"
    args = ["post-train", "--preset", "smoke", "--out", str(out), "--latents", str(cache), *FAST, "loop.steps=2"]
    assert main(args) == 0
    rows = read_metrics(out / "metrics.jsonl")
    assert [r["step"] for r in rows if "reward_mean" in r] == [1, 2]
    assert "latents:" in (out / "config.yaml").read_text()


@pytest.mark.slow
def test_post_train_a_saved_vpm_checkpoint_on_a_latent_cache(tmp_path):
    vpm_mod = pytest.importorskip("vampo.models.vpm")
    presets = pytest.importorskip("vampo.models.presets")
    latents_mod = pytest.importorskip("vampo.data.latents")
    torch.manual_seed(0)
    model = vpm_mod.VideoPredictionModel.from_config(presets.vpm_preset("tiny"), with_vae=False)
    model.save_pretrained(tmp_path / "vpm")
    _, c, h, w = model.latent_shape()
    g = torch.Generator().manual_seed(0)
    windows = [
        {
            "rgb_static": torch.zeros(2, 4, 4, 3, dtype=torch.uint8),
            "lang_emb": torch.randn(model.cfg.cond.text_dim, generator=g),
            "actions": torch.zeros(2, 7),
            "robot_obs": torch.zeros(15),
        }
        for _ in range(4)
    ]
    cache = latents_mod.encode_windows(
        windows,
        lambda fr: torch.randn(fr.shape[0], fr.shape[1], c, h, w, generator=g),
        tmp_path / "cache",
        gripper=False,
    )
    out = tmp_path / "run"
    args = [
        "--vpm",
        str(tmp_path / "vpm"),
        "--latents",
        str(cache),
        "eval_size=1",
        "loop.progress=false",
        "loop.batch_size=1",
        "grpo.group_size=2",
        "grpo.num_steps=2",
        "loop.steps=1",
    ]
    assert main(["post-train", "--preset", "smoke", "--out", str(out), *args]) == 0
    assert (out / "policy" / "unet").is_dir()  # the post-trained VPM, diffusers layout, for the next stage
    reloaded = vpm_mod.VideoPredictionModel.from_pretrained(out / "policy", with_vae=False)
    flat = lambda m: torch.cat([p.detach().reshape(-1) for p in m.unet.parameters()])  # noqa: E731
    assert flat(reloaded).shape == flat(model).shape and not torch.equal(flat(reloaded), flat(model))
