import numpy as np
import pytest

from vampo.eval.protocol import paired_bootstrap_diff, success_in_a_row, summarize_chains


def test_avg_len_is_the_sum_of_success_in_a_row():
    rng = np.random.default_rng(0)
    n = rng.integers(0, 6, size=500)
    s = summarize_chains(n, 5)
    assert s["avg_len"] == pytest.approx(sum(s["success_in_a_row"]))
    assert all(a >= b for a, b in zip(s["success_in_a_row"], s["success_in_a_row"][1:], strict=False))
    lo, hi = s["avg_len_ci95"]
    assert lo < s["avg_len"] < hi


def test_known_table():
    assert success_in_a_row([0, 1, 2, 5], 5) == [0.75, 0.5, 0.25, 0.25, 0.25]
    with pytest.raises(ValueError, match=r"\[0, 5\]"):
        success_in_a_row([6], 5)


def test_paired_bootstrap_interval_excludes_zero_for_a_clear_shift():
    rng = np.random.default_rng(1)
    a = rng.normal(size=200)
    out = paired_bootstrap_diff(a, a - 0.5 + 0.1 * rng.normal(size=200))
    assert out["ci95_high"] < 0 and out["mean_diff"] == pytest.approx(-0.5, abs=0.05)
