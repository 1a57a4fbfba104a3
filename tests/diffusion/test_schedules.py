import math

import pytest
import torch

from vampo.diffusion import check_sigmas, karras_sigmas


def test_karras_matches_formula():
    n, smin, smax, rho = 18, 0.002, 80.0, 7.0
    sig = karras_sigmas(n, smin, smax, rho)
    assert sig.shape == (n + 1,) and sig.dtype == torch.float32
    for i in range(n):
        expect = (smax ** (1 / rho) + i / (n - 1) * (smin ** (1 / rho) - smax ** (1 / rho))) ** rho
        assert math.isclose(float(sig[i]), expect, rel_tol=1e-6)
    assert float(sig[-1]) == 0.0
    assert bool((sig[1:] < sig[:-1]).all())
    check_sigmas(sig)


def test_karras_single_step_and_long_schedules():
    assert karras_sigmas(1, 0.002, 700.0).tolist() == pytest.approx([700.0, 0.0])
    long = karras_sigmas(1000, 0.002, 700.0)
    check_sigmas(long)  # strictly decreasing even at 1000 steps in float32


@pytest.mark.parametrize(
    "args, match",
    [
        ((0, 0.002, 80.0), "num_steps"),
        ((5, 80.0, 0.002), "sigma_min < sigma_max"),
        ((5, 0.0, 80.0), "sigma_min < sigma_max"),
        ((5, 0.002, float("inf")), "sigma_min < sigma_max"),
    ],
)
def test_karras_rejects_bad_arguments(args, match):
    with pytest.raises(ValueError, match=match):
        karras_sigmas(*args)


@pytest.mark.parametrize(
    "sigmas, match",
    [
        (torch.tensor([10.0, 1.0, 1.0, 0.0]), r"strictly decreasing; sigmas\[1\]"),
        (torch.tensor([1.0, 10.0, 0.0]), "strictly decreasing"),
        (torch.tensor([10.0, 1.0, 0.1]), "must end with 0"),
        (torch.tensor([0.0]), "at least 2"),
        (torch.ones(2, 2), "1-D"),
        (torch.tensor([10.0, float("nan"), 0.0]), "non-finite"),
    ],
)
def test_check_sigmas_names_the_problem(sigmas, match):
    with pytest.raises(ValueError, match=match):
        check_sigmas(sigmas)
