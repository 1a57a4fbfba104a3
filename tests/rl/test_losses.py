"""Clipped GRPO loss: formula, PPO's zero-gradient region (the reference used min), stats, KL penalty."""

import math

import pytest
import torch

from vampo.rl import gaussian_mean_kl, grpo_loss, loss_stats


def _grad(ratio: float, adv: float, eps: float = 0.2) -> float:
    lp = torch.tensor([math.log(ratio)], requires_grad=True)
    grpo_loss(lp, torch.zeros(1), torch.tensor([adv]), eps).backward()
    return float(lp.grad)


def test_value_is_the_max_of_negated_terms():
    ratio = torch.tensor([0.5, 1.1, 1.5, 0.7])
    adv = torch.tensor([1.0, -2.0, 1.0, -1.0])
    lp = ratio.log()
    per = torch.maximum(-ratio * adv, -ratio.clamp(0.8, 1.2) * adv)
    torch.testing.assert_close(grpo_loss(lp, torch.zeros(4), adv, 0.2), per.mean())
    # by hand: max(-0.5, -0.8) = -0.5; 2.2; max(-1.5, -1.2) = -1.2; max(0.7, 0.8) = 0.8
    torch.testing.assert_close(grpo_loss(lp, torch.zeros(4), adv, 0.2), torch.tensor((-0.5 + 2.2 - 1.2 + 0.8) / 4))


@pytest.mark.parametrize(
    ("ratio", "adv", "zero"),
    [
        (1.5, 1.0, True),  # A > 0, ρ > 1 + ε: clipped, no gradient
        (0.5, -1.0, True),  # A < 0, ρ < 1 − ε: clipped, no gradient
        (0.5, 1.0, False),  # A > 0, ρ < 1 − ε: PPO keeps the gradient (the reference's min zeroed it)
        (1.5, -1.0, False),  # A < 0, ρ > 1 + ε: PPO keeps the gradient (the reference's min zeroed it)
        (1.05, 1.0, False),  # inside the trust region
        (0.9, -1.0, False),
    ],
)
def test_clipped_terms_have_zero_gradient_exactly_where_ppo_says(ratio, adv, zero):
    g = _grad(ratio, adv)
    if zero:
        assert g == 0.0
    else:
        assert g == pytest.approx(-ratio * adv)  # d(−ρA)/d log ρ = −ρA


def test_per_frame_advantages_broadcast_one_ratio_per_sample():
    lp = torch.tensor([0.1, -0.1])
    adv = torch.tensor([[1.0, -1.0, 0.5], [2.0, 0.0, -1.0]])
    per = torch.stack([grpo_loss(lp, torch.zeros(2), adv[:, f], 0.2) for f in range(3)]).mean()
    torch.testing.assert_close(grpo_loss(lp, torch.zeros(2), adv, 0.2), per)


def test_on_policy_loss_is_minus_mean_advantage_and_stats():
    adv = torch.tensor([1.0, -0.5, 2.0])
    lp = torch.tensor([-1.0, -2.0, -3.0])
    assert float(grpo_loss(lp, lp.clone(), adv)) == pytest.approx(-float(adv.mean()))
    st = loss_stats(lp, lp, 0.2)
    assert (st.ratio_mean, st.ratio_min, st.ratio_max, st.clip_frac, st.approx_kl) == (1.0, 1.0, 1.0, 0.0, 0.0)
    st = loss_stats(torch.log(torch.tensor([0.5, 1.0, 1.1, 2.0])), torch.zeros(4), 0.2)
    assert st.clip_frac == 0.5 and st.ratio_min == pytest.approx(0.5) and st.ratio_max == pytest.approx(2.0)
    r = torch.tensor([0.5, 1.0, 1.1, 2.0])
    assert st.approx_kl == pytest.approx(float(((r - 1) - r.log()).mean()), rel=1e-6)


def test_gaussian_mean_kl_matches_the_closed_form_and_monte_carlo():
    g = torch.Generator().manual_seed(0)
    mu, ref, std = torch.randn(2, 3, 4, generator=g), torch.randn(2, 3, 4, generator=g), 0.7
    kl = gaussian_mean_kl(mu, ref, std)
    torch.testing.assert_close(kl, ((mu - ref) ** 2 / (2 * std**2)).flatten(1).mean(1))
    # Monte Carlo of E_p[log p − log q] for one coordinate pair
    x = mu[0, 0, 0] + std * torch.randn(200_000, generator=g, dtype=torch.float64)
    d = torch.distributions
    mc = (d.Normal(mu[0, 0, 0].double(), std).log_prob(x) - d.Normal(ref[0, 0, 0].double(), std).log_prob(x)).mean()
    assert float(mc) == pytest.approx(float((mu[0, 0, 0] - ref[0, 0, 0]) ** 2 / (2 * std**2)), abs=0.02)


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="clip_range"):
        grpo_loss(torch.zeros(2), torch.zeros(2), torch.zeros(2), 1.5)
    with pytest.raises(ValueError, match="old_log_probs"):
        grpo_loss(torch.zeros(2), torch.zeros(3), torch.zeros(2), 0.2)
