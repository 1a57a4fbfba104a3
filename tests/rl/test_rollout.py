"""Rollout with the group-shared first step: forward counts, equality with the per-sample path, storage."""

import pytest
import torch
from rl_fixtures import SIGMAS, CountingDenoiser

from vampo.diffusion import gaussian_log_prob, hybrid_sample
from vampo.rl.rollout import expand_cond, initial_noise, rollout


def _x(batch, seed=0):
    return initial_noise(tuple(batch.latents.shape), SIGMAS[0], torch.Generator().manual_seed(seed), "cpu")


def test_shared_first_step_runs_one_forward_per_condition_then_batches_the_tail(policy, batch):
    den = CountingDenoiser(policy)
    b, g = 3, 4
    ro = rollout(den, _x(batch), SIGMAS, batch.cond, g, generator=torch.Generator().manual_seed(1))
    assert den.calls == [b] + [b * g] * (len(SIGMAS) - 2)
    assert ro.sample.shape == (b * g, *batch.latents.shape[1:])
    assert ro.xs[0].shape[0] == b and ro.samples.shape == (1, b * g, *batch.latents.shape[1:])
    assert ro.log_probs.shape == (b * g, 1) and ro.trained_steps == [0]
    members = ro.samples[0].view(b, g, -1)
    assert not torch.allclose(members[:, 0], members[:, 1])  # G different ε per group


def test_per_sample_path_gives_the_same_samples_and_log_probs(policy, batch):
    outs = {}
    for share in (True, False):
        den = CountingDenoiser(policy)
        outs[share] = rollout(
            den, _x(batch), SIGMAS, batch.cond, 4, 2, torch.Generator().manual_seed(1), share_first_step=share
        )
        assert den.calls[0] == (3 if share else 12)
    a, b = outs[True], outs[False]
    torch.testing.assert_close(a.samples, b.samples, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(a.log_probs, b.log_probs, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(a.sample, b.sample, atol=1e-4, rtol=1e-4)


def test_matches_hybrid_sample_on_expanded_inputs(policy, batch):
    """G = 1 on the expanded batch with the same noise is `hybrid_sample` (the diffusion core's sampler)."""
    g = 2
    x = _x(batch)
    ro = rollout(policy, x, SIGMAS, batch.cond, g, 3, torch.Generator().manual_seed(5), share_first_step=False)
    noise = ro.samples - torch.stack([_means(policy, ro, i, batch.cond) for i in range(3)])
    noise = noise / ro.stds.view(-1, 1, 1, 1, 1, 1)
    with torch.no_grad():
        ref = hybrid_sample(policy, x.repeat_interleave(g, 0), SIGMAS, expand_cond(batch.cond, g), 3, noise=noise)
    torch.testing.assert_close(ro.sample, ref.sample, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(ro.log_probs, ref.log_probs, atol=1e-5, rtol=1e-5)


def _means(policy, ro, i, cond):
    from vampo.rl.update import step_mean

    with torch.no_grad():
        return step_mean(policy, ro.xs[i], ro.sigmas[i], ro.sigmas[i + 1], expand_cond(cond, ro.group_size), 1.0)


@pytest.mark.parametrize("share", [True, False])
def test_k_steps_and_all_steps(policy, batch, share):
    n = len(SIGMAS) - 1
    ro = rollout(policy, _x(batch), SIGMAS, batch.cond, 2, "all", torch.Generator().manual_seed(0), share)
    assert ro.samples.shape[0] == n and ro.log_probs.shape == (6, n)
    assert ro.trained_steps == list(range(n - 1))  # the step into σ = 0 is a Dirac (σ_up = 0)
    assert torch.equal(ro.log_probs[:, -1], torch.zeros(6))
    assert torch.equal(ro.sample, ro.samples[-1])
    for i in ro.trained_steps[1:]:
        assert ro.xs[i].shape[0] == 6 and torch.equal(ro.xs[i], ro.samples[i - 1])
    torch.testing.assert_close(
        ro.log_probs[:, 1], gaussian_log_prob(ro.samples[1], _means(policy, ro, 1, batch.cond), ro.stds[1])
    )


def test_callback_sees_the_shared_first_step_per_condition(policy, batch):
    seen = []
    rollout(
        policy,
        _x(batch),
        SIGMAS,
        batch.cond,
        4,
        1,
        torch.Generator().manual_seed(0),
        callback=lambda info: seen.append((info.i, info.x.shape[0], info.stochastic)),
    )
    assert seen[0] == (0, 3, True) and seen[1] == (1, 12, False) and len(seen) == len(SIGMAS) - 1


def test_chunking_bounds_batch_size_and_keeps_results(policy, batch):
    den = CountingDenoiser(policy)
    ro = rollout(den, _x(batch), SIGMAS, batch.cond, 2, 2, torch.Generator().manual_seed(0), chunk=1)
    assert den.calls[:3] == [1, 1, 1] and den.calls[3:5] == [2, 2]
    full = rollout(policy, _x(batch), SIGMAS, batch.cond, 2, 2, torch.Generator().manual_seed(0))
    torch.testing.assert_close(ro.sample, full.sample, atol=1e-5, rtol=1e-5)


def test_bad_arguments_are_named(policy, batch):
    with pytest.raises(ValueError, match="stochastic_steps"):
        rollout(policy, _x(batch), SIGMAS, batch.cond, 2, 99)
    with pytest.raises(ValueError, match="group_size"):
        rollout(policy, _x(batch), SIGMAS, batch.cond, 0)
