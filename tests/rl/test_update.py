"""The training step's recompute: shared-first-step loss and gradients equal the per-sample recompute."""

import pytest
import torch
from rl_fixtures import SIGMAS, CountingDenoiser

from vampo.rl import gaussian_mean_kl, grpo_loss
from vampo.rl.rollout import initial_noise, rollout
from vampo.rl.update import evaluate_step, sample_index


def _rollout(policy, batch, g=4, k=1, share=True, seed=0):
    x = initial_noise(tuple(batch.latents.shape), SIGMAS[0], torch.Generator().manual_seed(seed), "cpu")
    return rollout(policy, x, SIGMAS, batch.cond, g, k, torch.Generator().manual_seed(seed + 1), share)


def _loss_and_grads(policy, ro, batch, share, adv, kl_ref=None):
    policy.zero_grad(set_to_none=True)
    conditions = torch.arange(ro.num_conditions)
    total = 0.0
    for i in ro.trained_steps:
        ev = evaluate_step(policy, ro, i, batch.cond, conditions, share=share if i == 0 else None)
        loss = grpo_loss(ev.log_probs, ro.log_probs[:, i], adv, 0.2)
        if kl_ref is not None:
            mean = ev.mean if not ev.shared else ev.mean.repeat_interleave(ro.group_size, 0)
            loss = loss + 0.1 * gaussian_mean_kl(mean, kl_ref[i], ro.stds[i]).mean()
        loss.backward()
        total += float(loss.detach())
    return total, [p.grad.clone() for p in policy.parameters()]


def test_recompute_is_exactly_on_policy(policy, batch):
    for share in (True, False):
        ro = _rollout(policy, batch, k=2, share=share)
        for i in ro.trained_steps:
            ev = evaluate_step(policy, ro, i, batch.cond, torch.arange(3))
            ratio = torch.exp(ev.log_probs - ro.log_probs[:, i])
            assert torch.equal(ratio, torch.ones_like(ratio))  # exactly 1.0, not merely close


@pytest.mark.parametrize("k", [1, 3])
def test_shared_loss_and_gradients_equal_the_per_sample_recompute(policy, batch, k):
    ro = _rollout(policy, batch, g=4, k=k)
    adv = torch.randn(12, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():  # move off-policy so that the clip is active for some terms
        for p in policy.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())))
    loss_s, grads_s = _loss_and_grads(policy, ro, batch, True, adv)
    loss_p, grads_p = _loss_and_grads(policy, ro, batch, False, adv)
    assert loss_s == pytest.approx(loss_p, rel=1e-5, abs=1e-7)
    assert any(float(g.abs().max()) > 0 for g in grads_s)
    for gs, gp in zip(grads_s, grads_p, strict=True):
        torch.testing.assert_close(gs, gp, rtol=1e-4, atol=1e-6)


def test_shared_update_runs_one_forward_per_condition(policy, batch):
    ro = _rollout(policy, batch, g=8)
    den = CountingDenoiser(policy)
    ev = evaluate_step(den, ro, 0, batch.cond, torch.tensor([0, 2]))
    assert den.calls == [2] and ev.log_probs.shape == (16,) and ev.mean.shape[0] == 2
    den.calls.clear()
    evaluate_step(den, ro, 0, batch.cond, torch.tensor([0, 2]), share=False)
    assert den.calls == [16]


def test_kl_penalty_is_the_same_computed_once_per_group(policy, batch):
    import copy

    ro = _rollout(policy, batch, g=4)
    ref = copy.deepcopy(policy)
    with torch.no_grad():
        for p in policy.parameters():
            p.mul_(1.01)
        ref_mean = evaluate_step(ref, ro, 0, batch.cond, torch.arange(3)).mean  # (B, ...) once per group
    ev = evaluate_step(policy, ro, 0, batch.cond, torch.arange(3))
    kl_group = gaussian_mean_kl(ev.mean, ref_mean, ro.stds[0])
    kl_sample = gaussian_mean_kl(ev.mean.repeat_interleave(4, 0), ref_mean.repeat_interleave(4, 0), ro.stds[0])
    assert float(kl_group.detach().min()) > 0
    torch.testing.assert_close(kl_group.mean(), kl_sample.mean())


def test_sample_index_is_group_major():
    assert sample_index(torch.tensor([0, 2]), 3).tolist() == [0, 1, 2, 6, 7, 8]
