"""The GRPO step in the chassis: one iteration, hygiene (on-policy ratio, skipped non-finite steps), options,
accumulation, and an exact resume of a whole post-training run."""

import math

import pytest
import torch
from rl_fixtures import SIZE

from vampo.rewards import REWARDS, register_reward
from vampo.rl import grpo as grpo_mod
from vampo.rl.grpo import GRPO, Batch, ConditionSampler, GRPOConfig, collate
from vampo.rl.toy import SyntheticLatents, toy_policy, vpm_cond
from vampo.train import DistInfo, LoopConfig, RunFolder, Trainer, read_metrics


def _grpo(policy=None, loop=None, **kw) -> GRPO:
    policy = policy if policy is not None else toy_policy(SIZE)
    base = dict(batch_size=3, lr=1e-3, grad_clip=1.0, tensorboard=False, progress=False)
    trainer = Trainer(LoopConfig(**{**base, **(loop or {})}), policy)
    return GRPO(policy, GRPOConfig(**{**dict(group_size=4, num_steps=5, sigma_max=80.0), **kw}), trainer)


def _flat(module):
    return torch.cat([p.detach().reshape(-1) for p in module.parameters()])


@pytest.mark.parametrize("share", [True, False])
def test_iteration_updates_and_logs_everything(batch, share):
    g = _grpo(share_first_step=share)
    before = _flat(g.policy)
    m = g.iteration(0, batch)
    for key in ("reward_mean", "reward_std", "zero_std_frac", "ratio_mean", "ratio_min", "ratio_max", "clip_frac",
                "approx_kl", "grad_norm", "loss", "time_rollout", "time_reward", "time_opt", "skipped"):  # fmt: skip
        assert key in m and math.isfinite(m[key]), key
    assert m["first_ratio_dev"] == 0.0  # the first inner step is exactly on-policy
    assert m["ratio_mean"] == 1.0 and m["clip_frac"] == 0.0 and m["skipped"] == 0.0
    assert m["items"] == 3 * 4
    assert not torch.equal(before, _flat(g.policy))
    assert g.trainer.updates == 1


def test_several_epochs_and_minibatches_go_off_policy_after_the_first_step(dataset):
    batch = collate([dataset[i] for i in range(4)], vpm_cond, "cpu")
    g = _grpo(loop=dict(batch_size=4, lr=5e-3), ppo_epochs=3, num_minibatches=2)
    m = g.iteration(0, batch)
    assert m["first_ratio_dev"] == 0.0
    assert m["ratio_max"] > 1.0 or m["ratio_min"] < 1.0  # later minibatches see the updated policy
    assert g.trainer.updates == 6


def test_gradient_accumulation_gives_the_update_of_the_whole_minibatch(dataset):
    """grad_accum splits a minibatch of conditions into micro-batches: same loss and update, smaller calls."""
    batch = collate([dataset[i] for i in range(4)], vpm_cond, "cpu")
    runs = []
    for accum in (1, 2):
        g = _grpo(loop=dict(batch_size=4, grad_accum=accum))
        m = g.iteration(0, batch)
        runs.append((m, _flat(g.policy)))
    (m1, p1), (m2, p2) = runs
    assert m2["first_ratio_dev"] == 0.0  # the rollout was taken with the micro-batch shapes too
    assert m1["loss"] == pytest.approx(m2["loss"], abs=1e-6)
    torch.testing.assert_close(p1, p2, atol=1e-6, rtol=1e-5)
    with pytest.raises(ValueError, match="loop.grad_accum"):
        _grpo(loop=dict(batch_size=4, grad_accum=3))


def test_shared_and_per_sample_training_give_the_same_run(batch):
    runs = []
    for share in (True, False):
        g = _grpo(share_first_step=share)
        ms = [g.iteration(i, batch) for i in range(2)]
        runs.append((ms, _flat(g.policy)))
    (ma, pa), (mb, pb) = runs
    torch.testing.assert_close(pa, pb, atol=1e-5, rtol=1e-4)
    for a, b in zip(ma, mb, strict=True):
        assert a["reward_mean"] == pytest.approx(b["reward_mean"], abs=1e-4)


def test_non_finite_reward_skips_the_update(batch):
    @register_reward("nan_test")
    def nan_reward(pred, target, **_):
        return torch.full((pred.shape[0],), float("nan"))

    try:
        g = _grpo(reward="nan_test")
        before = _flat(g.policy)
        m = g.iteration(0, batch)
    finally:
        REWARDS.pop("nan_test")
    assert m["skipped"] == 1.0 and m["skipped_reason"] == "reward"
    assert torch.equal(before, _flat(g.policy))


def test_non_finite_loss_skips_the_optimizer_step(batch, monkeypatch):
    g = _grpo()
    real = grpo_mod.grpo_loss
    monkeypatch.setattr(grpo_mod, "grpo_loss", lambda *a, **k: real(*a, **k) * float("nan"))
    before = _flat(g.policy)
    opt_state_before = len(g.trainer.opt.state)
    m = g.iteration(0, batch)
    assert m["skipped"] == 1.0 and g.trainer.skipped == 1 and g.trainer.updates == 0
    assert torch.equal(before, _flat(g.policy)) and len(g.trainer.opt.state) == opt_state_before


def test_kl_penalty_starts_at_zero_and_grows(batch):
    g = _grpo(loop=dict(lr=1e-2), kl_coef=0.1)
    m1 = g.iteration(0, batch)
    m2 = g.iteration(1, batch)
    assert m1["kl_ref"] == 0.0 and m2["kl_ref"] > 0.0


def test_ddpo_option_works_without_groups(batch):
    g = _grpo(algo="ddpo", group_size=1, ddpo_min_count=2)
    for i in range(3):
        m = g.iteration(i, batch)
    assert m["skipped"] == 0.0 and math.isfinite(m["loss"])
    assert set(g.tracker.buffers) == set(batch.keys)
    state = g.checkpoint_state()
    other = _grpo(algo="ddpo", group_size=1, ddpo_min_count=2)
    other.load_checkpoint_state(state)  # the reward buffers survive a checkpoint exactly (JSON)
    assert {k: [t.tolist() for t in v] for k, v in other.tracker.buffers.items()} == {
        k: [t.tolist() for t in v] for k, v in g.tracker.buffers.items()
    }


def test_per_frame_reward_and_five_stochastic_steps(batch):
    g = _grpo(reward="latent_per_frame", stochastic_steps=4, adv_clip=2.0)
    m = g.iteration(0, batch)
    assert m["first_ratio_dev"] == 0.0 and math.isfinite(m["loss"])


def test_heldout_evaluation_uses_the_same_noise_every_time(batch):
    g = _grpo()
    a, b = g.evaluate(batch, seed=7), g.evaluate(batch, seed=7)
    assert a == b and len(a["heldout_l1_per_sample"]) == 3


def test_config_errors_name_the_key():
    with pytest.raises(ValueError, match="grpo.num_minibatches"):
        GRPOConfig(num_minibatches=2).validate(batch_size=3)
    with pytest.raises(ValueError, match="grpo.group_size"):
        GRPOConfig(group_size=1).validate(batch_size=3)
    with pytest.raises(ValueError, match="grpo.reward.*unknown reward"):
        GRPOConfig(reward="nope").validate(batch_size=3)


def _strip(rows):
    return [{k: v for k, v in r.items() if not k.startswith("time") and k != "items_per_s"} for r in rows]


@pytest.mark.parametrize("ema", [0.0, 0.5])
def test_resume_reproduces_the_uninterrupted_run_exactly(tmp_path, ema):
    data = SyntheticLatents(12, SIZE, seed=1)
    held = collate([data[i] for i in range(3)], vpm_cond, "cpu")

    def run(out, steps, resume=False):
        policy = toy_policy(SIZE)
        loop = LoopConfig(steps=steps, batch_size=3, lr=1e-3, ema_decay=ema, log_every=1, eval_every=2,
                          eval_at_start=True, checkpoint_every=2, tensorboard=False, progress=False)  # fmt: skip
        with RunFolder(out, "post_train", loop, resume=resume, exempt=("steps",)) as folder:
            trainer = Trainer(loop, policy, run=folder)
            g = GRPO(policy, GRPOConfig(group_size=4, num_steps=5, sigma_max=80.0, ppo_epochs=2), trainer)
            sampler = ConditionSampler(len(data), 3, 0, DistInfo())

            def step_fn(step, _):
                idx = sampler.indices(step)
                return g.iteration(step, collate([data[i] for i in idx], vpm_cond, "cpu", keys=idx))

            trainer.fit(step_fn, lambda s: g.evaluate(held, 1234), resume=resume, stateful=g)
        return policy, read_metrics(out / "metrics.jsonl")

    full_p, full = run(tmp_path / "a", 4)
    run(tmp_path / "b", 2)
    res_p, resumed = run(tmp_path / "b", 4, resume=True)
    assert _strip(resumed) == _strip(full)
    assert [r["step"] for r in full] == [0, 1, 2, 3, 4] and "heldout_l1" in full[0] and "heldout_l1" in full[2]
    assert torch.equal(_flat(full_p), _flat(res_p))


def test_condition_sampler_gives_ranks_disjoint_conditions_and_is_stateless():
    s0 = ConditionSampler(10, 3, seed=0, info=DistInfo(rank=0, world_size=2))
    s1 = ConditionSampler(10, 3, seed=0, info=DistInfo(rank=1, world_size=2))
    a, b = s0.indices(0) + s0.indices(1)[:2], s1.indices(0) + s1.indices(1)[:2]  # one epoch of each shard
    assert set(a).isdisjoint(b) and len(set(a)) == 5
    assert s0.indices(7) == ConditionSampler(10, 3, seed=0, info=DistInfo(rank=0, world_size=2)).indices(7)


def test_first_step_callback_reaches_the_rollout(batch):
    g = _grpo()
    seen = []
    g.callback = lambda info: seen.append((info.i, info.x.shape[0]))
    g.iteration(0, batch)
    assert seen[0] == (0, 3)  # one first-step forward per condition (where features are captured)


def _count_forwards(monkeypatch, classes: tuple[type, ...]) -> dict[str, int]:
    """Calls of each class's forward (recomputations included: they call forward, not always the module)."""
    counts = {c.__name__: 0 for c in classes}
    for cls in classes:
        real = cls.forward

        def forward(self, *a, _real=real, _name=cls.__name__, **k):
            counts[_name] += 1
            return _real(self, *a, **k)

        monkeypatch.setattr(cls, "forward", forward)
    return counts


@pytest.mark.slow
def test_tiny_vpm_gradient_checkpointing_recomputes_during_the_update(monkeypatch):
    """GRPO's update runs with dropout off (eval mode): checkpointing must stay on there — every resnet and
    temporal block of the update's forward runs once more (the recompute in backward) than without it."""
    from diffusers.models.attention import TemporalBasicTransformerBlock
    from diffusers.models.resnet import SpatioTemporalResBlock
    from diffusers.models.unets.unet_3d_blocks import UNetMidBlockSpatioTemporal

    from vampo.models.presets import vpm_preset
    from vampo.models.vpm import VideoPredictionModel

    counted = {}
    for ckpt in (False, True):
        torch.manual_seed(0)
        model = VideoPredictionModel.from_config(vpm_preset("tiny"), with_vae=False)
        f, c, h, w = model.latent_shape()
        gen = torch.Generator().manual_seed(0)
        latents = torch.randn(1, 2, c, h, w, generator=gen)  # 2 frames keep it fast
        text = torch.randn(1, 1, model.cfg.cond.text_dim, generator=gen)
        b = Batch(latents=latents, cond={"first_latent": latents[:, 0], "text": text}, keys=[0])
        g = _grpo(model, loop=dict(batch_size=1, gradient_checkpointing=ckpt), group_size=2, num_steps=2)
        assert model.unet.is_gradient_checkpointing == ckpt
        with monkeypatch.context() as mp:
            counts = _count_forwards(mp, (SpatioTemporalResBlock, TemporalBasicTransformerBlock,
                                          UNetMidBlockSpatioTemporal))  # fmt: skip
            with torch.no_grad():  # the rollout's share of the forwards (no gradients: never recomputed)
                g.do_rollout(b, g.generator(0))
            rollout_counts = dict(counts)
            m = g.iteration(0, b)
        assert m["first_ratio_dev"] == 0.0 and m["grad_norm"] > 0
        counted[ckpt] = {k: v - 2 * rollout_counts[k] for k, v in counts.items()}  # the update's forwards
    off, on = counted[False], counted[True]
    assert all(v > 0 for v in off.values())
    assert on["TemporalBasicTransformerBlock"] == 2 * off["TemporalBasicTransformerBlock"]  # ours (diffusers: none)
    # diffusers runs the mid block's first resnet outside its checkpoint: once per mid-block call
    mid = off["UNetMidBlockSpatioTemporal"]
    assert on["SpatioTemporalResBlock"] == 2 * off["SpatioTemporalResBlock"] - mid
