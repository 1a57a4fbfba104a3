"""`LoopConfig.lr_schedule`: warm-up then constant or cosine, closed form, and what the loop logs."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from vampo.models.training import LoopConfig, learning_rate, train_loop
from vampo.runlog import read_metrics


def test_constant_and_cosine_closed_form():
    const = LoopConfig(steps=10, lr=2.0, warmup_steps=4)
    assert [learning_rate(const, i) for i in range(6)] == [0.5, 1.0, 1.5, 2.0, 2.0, 2.0]
    cos = LoopConfig(steps=10, lr=2.0, warmup_steps=2, lr_schedule="cosine")
    assert learning_rate(cos, 0) == 1.0 and learning_rate(cos, 1) == 2.0  # warm-up
    for i in range(2, 10):  # then 2 · ½(1 + cos(π (i − 2) / 8))
        assert learning_rate(cos, i) == pytest.approx(1.0 + math.cos(math.pi * (i - 2) / 8))
    assert learning_rate(LoopConfig(steps=4, lr=1.0, lr_schedule="cosine"), 0) == 1.0  # no warm-up
    with pytest.raises(ValueError, match="loop.lr_schedule must be 'constant' or 'cosine', got 'linear'"):
        learning_rate(LoopConfig(lr_schedule="linear"), 0)


def test_loop_applies_and_logs_the_cosine_lr(tmp_path):
    net = nn.Linear(2, 1)
    loop = LoopConfig(steps=6, batch_size=1, lr=0.1, warmup_steps=1, lr_schedule="cosine", log_every=1,
                      checkpoint_every=100, device="cpu", tensorboard=False)  # fmt: skip

    def step(i, g):
        return net(torch.ones(1, 2)).pow(2).mean(), {}, 1

    train_loop(loop, net, list(net.parameters()), step, tmp_path, loop, False, desc="t")
    rows = read_metrics(tmp_path / "metrics.jsonl")
    assert [r["lr"] for r in rows] == pytest.approx([learning_rate(loop, i) for i in range(6)])
    assert rows[-1]["lr"] < rows[1]["lr"] / 5
    with pytest.raises(ValueError, match="lr_schedule"):
        train_loop(LoopConfig(lr_schedule="step", device="cpu"), net, list(net.parameters()), step, tmp_path / "b",
                   loop, False, desc="t")  # fmt: skip
