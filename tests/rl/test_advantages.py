"""Group advantages (within each group only, group-major), per frame, clipping, zero-std, DDPO tracker."""

import pytest
import torch

from vampo.rl import PerConditionStatTracker, group_advantages, zero_std_fraction


def test_closed_form_for_one_group():
    r = torch.tensor([1.0, 2.0, 3.0, 6.0])
    std = torch.tensor(((1 - 3) ** 2 + (2 - 3) ** 2 + 0 + 9) / 4).sqrt()  # population std of the group
    torch.testing.assert_close(group_advantages(r, 4, eps=0.0), (r - 3) / std)


def test_normalised_within_each_group_only_not_across_prompts():
    # Two prompts with very different reward scales; group-major layout [p0 g0..g3, p1 g0..g3].
    r = torch.tensor([0.0, 1.0, 2.0, 3.0, 100.0, 110.0, 120.0, 130.0])
    a = group_advantages(r, 4)
    per_group = a.view(2, 4)
    torch.testing.assert_close(per_group.mean(1), torch.zeros(2), atol=1e-6, rtol=0)
    torch.testing.assert_close(per_group.std(1, correction=0), torch.ones(2), atol=1e-6, rtol=0)
    torch.testing.assert_close(per_group[0], per_group[1])  # same within-group ranking, same advantages
    # The reference defect: a tiled (G, B) layout reshaped as (B, G) mixes prompts in each "group".
    tiled = r.view(2, 4).t().reshape(-1)  # [p0g0, p1g0, p0g1, p1g1, ...]
    wrong = tiled.view(-1, 4)  # rows now hold 2 members of each prompt
    wrong_adv = (wrong - wrong.mean(1, keepdim=True)) / wrong.std(1, keepdim=True, correction=0)
    assert not torch.allclose(wrong_adv.t().reshape(-1).view(2, 4), per_group, atol=1e-2)


def test_zero_std_group_gets_zero_advantage_not_nan():
    r = torch.tensor([0.3, 0.3, 0.3, 1.0, 2.0, 3.0])
    for eps in (1e-8, 0.0):
        a = group_advantages(r, 3, eps=eps)
        assert torch.isfinite(a).all()
        assert torch.equal(a[:3], torch.zeros(3))
    assert zero_std_fraction(r, 3) == 0.5


def test_per_frame_rewards_normalise_per_frame_within_groups():
    g = torch.Generator().manual_seed(0)
    r = torch.randn(6, 5, generator=g)  # (B·G, F), G = 3
    a = group_advantages(r, 3)
    assert a.shape == (6, 5)
    for f in range(5):
        torch.testing.assert_close(a[:, f], group_advantages(r[:, f], 3))


def test_advantage_clip():
    r = torch.tensor([0.0] * 7 + [1.0])  # the odd one out has A = sqrt(7) ≈ 2.65
    a = group_advantages(r, 8, clip=2.0)
    assert float(a.max()) == pytest.approx(2.0)
    assert float(group_advantages(r, 8).max()) == pytest.approx(7**0.5, rel=1e-5)


def test_bad_group_size_is_named():
    with pytest.raises(ValueError, match="groups of 4"):
        group_advantages(torch.zeros(6), 4)


def test_ddpo_tracker_uses_batch_stats_until_min_count_then_per_condition_stats():
    t = PerConditionStatTracker(buffer_size=10, min_count=3, eps=0.0)
    a = t.update([0, 0, 1, 1], torch.tensor([1.0, 3.0, 10.0, 30.0]))
    batch = torch.tensor([1.0, 3.0, 10.0, 30.0])
    torch.testing.assert_close(a, (batch - batch.mean()) / batch.std(correction=0))
    a = t.update([0, 1], torch.tensor([2.0, 20.0]))  # each key now has 3 rewards: its own stats
    torch.testing.assert_close(a, torch.tensor([0.0, 0.0]), atol=1e-6, rtol=0)
    state = t.state_dict()
    t2 = PerConditionStatTracker()
    t2.load_state_dict(state)
    torch.testing.assert_close(t2.update([0], torch.tensor([5.0])), t.update([0], torch.tensor([5.0])))
