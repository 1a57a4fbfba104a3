"""The GRPO trainer: one iteration, hygiene (on-policy ratio, skipped non-finite steps), options, resume."""

import math

import pytest
import torch
from rl_fixtures import SIZE

from vampo.rewards import REWARDS, register_reward
from vampo.rl import trainer as trainer_mod
from vampo.rl.toy import SyntheticLatents, toy_policy, vpm_cond
from vampo.rl.trainer import FitConfig, GRPOConfig, GRPOTrainer, collate, fit


def _cfg(**kw):
    base = dict(group_size=4, batch_size=2, num_steps=5, sigma_max=80.0, lr=1e-3, grad_clip=1.0)
    return GRPOConfig(**{**base, **kw})


def _flat(module):
    return torch.cat([p.detach().reshape(-1) for p in module.parameters()])


@pytest.mark.parametrize("share", [True, False])
def test_iteration_updates_and_logs_everything(batch, share):
    t = GRPOTrainer(toy_policy(SIZE), _cfg(share_first_step=share, batch_size=3))
    before = _flat(t.policy)
    m = t.iteration(batch)
    for key in (
        "reward_mean",
        "reward_std",
        "zero_std_frac",
        "ratio_mean",
        "ratio_min",
        "ratio_max",
        "clip_frac",
        "approx_kl",
        "grad_norm",
        "loss",
        "time_rollout",
        "time_reward",
        "time_opt",
        "skipped",
    ):
        assert key in m and math.isfinite(m[key]), key
    assert m["first_ratio_dev"] == 0.0  # the first inner step is exactly on-policy
    assert m["ratio_mean"] == 1.0 and m["clip_frac"] == 0.0 and m["skipped"] == 0.0
    assert not torch.equal(before, _flat(t.policy))
    assert t.step == 1


def test_several_epochs_and_minibatches_go_off_policy_after_the_first_step(dataset):
    batch = collate([dataset[i] for i in range(4)], vpm_cond, "cpu")
    t = GRPOTrainer(toy_policy(SIZE), _cfg(batch_size=4, ppo_epochs=3, num_minibatches=2, lr=5e-3))
    m = t.iteration(batch)
    assert m["first_ratio_dev"] == 0.0
    assert m["ratio_max"] > 1.0 or m["ratio_min"] < 1.0  # later minibatches see the updated policy


def test_shared_and_per_sample_training_give_the_same_run(batch):
    runs = []
    for share in (True, False):
        t = GRPOTrainer(toy_policy(SIZE), _cfg(share_first_step=share, batch_size=3))
        ms = [t.iteration(batch) for _ in range(2)]
        runs.append((ms, _flat(t.policy)))
    (ma, pa), (mb, pb) = runs
    torch.testing.assert_close(pa, pb, atol=1e-5, rtol=1e-4)
    for a, b in zip(ma, mb, strict=True):
        assert a["reward_mean"] == pytest.approx(b["reward_mean"], abs=1e-4)


def test_non_finite_reward_skips_the_update(batch):
    @register_reward("nan_test")
    def nan_reward(pred, target, **_):
        return torch.full((pred.shape[0],), float("nan"))

    try:
        t = GRPOTrainer(toy_policy(SIZE), _cfg(reward="nan_test", batch_size=3))
        before = _flat(t.policy)
        m = t.iteration(batch)
    finally:
        REWARDS.pop("nan_test")
    assert m["skipped"] == 1.0 and m["skipped_reason"] == "reward"
    assert torch.equal(before, _flat(t.policy))


def test_non_finite_loss_skips_the_optimizer_step(batch, monkeypatch):
    t = GRPOTrainer(toy_policy(SIZE), _cfg(batch_size=3))
    real = trainer_mod.grpo_loss
    monkeypatch.setattr(trainer_mod, "grpo_loss", lambda *a, **k: real(*a, **k) * float("nan"))
    before = _flat(t.policy)
    opt_state_before = len(t.opt.state)
    m = t.iteration(batch)
    assert m["skipped"] == 1.0
    assert torch.equal(before, _flat(t.policy)) and len(t.opt.state) == opt_state_before


def test_kl_penalty_starts_at_zero_and_grows(batch):
    t = GRPOTrainer(toy_policy(SIZE), _cfg(kl_coef=0.1, batch_size=3, lr=1e-2))
    m1 = t.iteration(batch)
    m2 = t.iteration(batch)
    assert m1["kl_ref"] == 0.0 and m2["kl_ref"] > 0.0


def test_ema_weights_are_used_for_evaluation(batch):
    t = GRPOTrainer(toy_policy(SIZE), _cfg(ema_decay=0.5, batch_size=3, lr=1e-2))
    t.iteration(batch)
    live = _flat(t.policy)
    ema = torch.cat([e.reshape(-1) for e in t.ema])
    assert not torch.equal(live, ema)
    with t.ema_weights():
        assert torch.equal(_flat(t.policy), ema)
    assert torch.equal(_flat(t.policy), live)


def test_ddpo_option_works_without_groups(batch):
    t = GRPOTrainer(toy_policy(SIZE), _cfg(algo="ddpo", group_size=1, batch_size=3, ddpo_min_count=2))
    for _ in range(3):
        m = t.iteration(batch)
    assert m["skipped"] == 0.0 and math.isfinite(m["loss"])
    assert set(t.tracker.buffers) == set(batch.keys)


def test_per_frame_reward_and_five_stochastic_steps(batch):
    t = GRPOTrainer(toy_policy(SIZE), _cfg(reward="latent_per_frame", stochastic_steps=4, batch_size=3, adv_clip=2.0))
    m = t.iteration(batch)
    assert m["first_ratio_dev"] == 0.0 and math.isfinite(m["loss"])


def test_heldout_evaluation_uses_the_same_noise_every_time(batch):
    t = GRPOTrainer(toy_policy(SIZE), _cfg(batch_size=3))
    a, b = t.evaluate(batch, seed=7), t.evaluate(batch, seed=7)
    assert a == b and len(a["heldout_l1_per_sample"]) == 3


def test_config_errors_name_the_key():
    with pytest.raises(ValueError, match="grpo.num_minibatches"):
        _cfg(batch_size=3, num_minibatches=2).validate()
    with pytest.raises(ValueError, match="grpo.group_size"):
        _cfg(group_size=1).validate()
    with pytest.raises(ValueError, match="unknown reward"):
        _cfg(reward="nope").validate()


def _strip(rows):
    return [{k: v for k, v in r.items() if not k.startswith("time")} for r in rows]


@pytest.mark.parametrize("ema", [None, 0.5])
def test_resume_reproduces_the_uninterrupted_run_exactly(tmp_path, ema):
    data = SyntheticLatents(12, SIZE, seed=1)
    held = collate([data[i] for i in range(3)], vpm_cond, "cpu")
    cfg = _cfg(ema_decay=ema, ppo_epochs=2)

    def run(out, steps, resume=False):
        t = GRPOTrainer(toy_policy(SIZE), cfg)
        fc = FitConfig(steps=steps, eval_every=2, checkpoint_every=2, progress=False)
        return t, fit(t, data, vpm_cond, fc, out=out, heldout=held, resume=resume)

    full_t, full = run(tmp_path / "a", 4)
    run(tmp_path / "b", 2)
    res_t, resumed = run(tmp_path / "b", 4, resume=True)
    assert _strip(resumed) == _strip([r for r in full if r["step"] > 2])
    assert torch.equal(_flat(full_t.policy), _flat(res_t.policy))
    assert (tmp_path / "b" / "checkpoint" / "policy.safetensors").is_file()
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        run(tmp_path / "c", 2, resume=True)


def test_condition_sampler_gives_ranks_disjoint_conditions_and_is_stateless():
    from vampo.rl.distributed import DistInfo
    from vampo.rl.trainer import ConditionSampler

    s0 = ConditionSampler(10, 3, seed=0, info=DistInfo(rank=0, world_size=2))
    s1 = ConditionSampler(10, 3, seed=0, info=DistInfo(rank=1, world_size=2))
    a, b = s0.indices(0) + s0.indices(1)[:2], s1.indices(0) + s1.indices(1)[:2]  # one epoch of each shard
    assert set(a).isdisjoint(b) and len(set(a)) == 5
    assert s0.indices(7) == ConditionSampler(10, 3, seed=0, info=DistInfo(rank=0, world_size=2)).indices(7)


def test_first_step_callback_reaches_the_rollout(batch):
    t = GRPOTrainer(toy_policy(SIZE), _cfg(batch_size=3))
    seen = []
    t.callback = lambda info: seen.append((info.i, info.x.shape[0]))
    t.iteration(batch)
    assert seen[0] == (0, 3)  # one first-step forward per condition (where features are captured)


@pytest.mark.slow
def test_tiny_vpm_with_gradient_checkpointing():
    vpm = pytest.importorskip("vampo.models.vpm")
    presets = pytest.importorskip("vampo.models.presets")
    torch.manual_seed(0)
    model = vpm.VideoPredictionModel.from_config(presets.vpm_preset("tiny"), with_vae=False)
    f, c, h, w = model.latent_shape()
    g = torch.Generator().manual_seed(0)
    latents = torch.randn(1, 2, c, h, w, generator=g)  # 2 frames keep it fast
    text = torch.randn(1, 1, model.cfg.cond.text_dim, generator=g)
    from vampo.rl.trainer import Batch

    b = Batch(latents=latents, cond={"first_latent": latents[:, 0], "text": text}, keys=[0])
    t = GRPOTrainer(model, _cfg(batch_size=1, group_size=2, num_steps=2, gradient_checkpointing=True))
    assert model.unet.is_gradient_checkpointing
    m = t.iteration(b)
    assert m["first_ratio_dev"] == 0.0 and m["grad_norm"] > 0
