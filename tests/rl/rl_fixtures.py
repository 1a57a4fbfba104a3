"""Shared helpers of the RL tests: the toy conv video denoiser sizes, a schedule, a call-counting wrapper."""

import torch

from vampo.diffusion import karras_sigmas
from vampo.rl.toy import ToySize

SIZE = ToySize(frames=3, channels=2, size=6, text_dim=8, hidden=8, num_tasks=3)
SIGMAS = karras_sigmas(6, 0.002, 80.0)


class CountingDenoiser(torch.nn.Module):
    """Wraps a denoiser and records the batch size of every call."""

    def __init__(self, inner):
        super().__init__()
        self.inner = inner
        self.calls: list[int] = []

    def forward(self, x, sigma, cond):
        self.calls.append(x.shape[0])
        return self.inner(x, sigma, cond)
