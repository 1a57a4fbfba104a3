"""Shared test settings: offline hubs, EGL for MuJoCo, one torch thread."""

import os

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Tiny models run fastest on one thread; two threads on a shared 2-core machine stall in OpenMP (×10–50)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


_RNG_LIKE = ("randn_like", "rand_like", "randint_like")
_RNG_NEW = ("randn", "rand", "randint", "randperm", "normal")


@pytest.fixture
def rng_device_guard(monkeypatch):
    """Every seeded draw asserts its generator's device equals the device of the tensor it fills (what CUDA
    enforces: "Expected a 'cuda' device type for generator"); yields a counter of the draws it saw."""
    seen = {"draws": 0}

    def check(name: str, g: torch.Generator | None, device: torch.device) -> None:
        if g is None:
            return
        seen["draws"] += 1
        assert g.device.type == device.type, f"torch.{name}: generator on {g.device}, tensor on {device}"

    def wrap_new(name: str, fn):
        def guarded(*args, **kwargs):
            out = kwargs.get("out")
            device = torch.device(kwargs["device"]) if kwargs.get("device") is not None else (
                out.device if out is not None else torch.get_default_device())  # fmt: skip
            check(name, kwargs.get("generator"), device)
            return fn(*args, **kwargs)

        return guarded

    def wrap_like(name: str, fn):
        def guarded(t, *args, **kwargs):
            device = torch.device(kwargs["device"]) if kwargs.get("device") is not None else t.device
            check(name, kwargs.get("generator"), device)
            return fn(t, *args, **kwargs)

        return guarded

    for name in _RNG_NEW:
        monkeypatch.setattr(torch, name, wrap_new(name, getattr(torch, name)))
    for name in _RNG_LIKE:
        if hasattr(torch, name):
            monkeypatch.setattr(torch, name, wrap_like(name, getattr(torch, name)))
    yield seen
