"""Every seeded draw of the stages happens on its generator's device (`rng_device_guard`, tests/conftest.py):
the rollout, post-train, train-agm and `predict_actions` through the evaluation's controller."""

from __future__ import annotations

import numpy as np
import torch
from test_kill_mid_save import _stage

from vampo.eval.controller import PolicyController, policy_device
from vampo.models.assets import load_shipped_policy
from vampo.rl.rollout import initial_noise, rollout
from vampo.rl.toy import ToySize, toy_policy


def test_rollout_draws_on_the_tensors_device(rng_device_guard):
    policy = toy_policy(ToySize(frames=2, channels=2, size=4, text_dim=4), seed=0)
    g = torch.Generator().manual_seed(0)
    x = initial_noise((2, 2, 2, 4, 4), torch.tensor(80.0), g, torch.device("cpu"))
    cond = {"first_latent": torch.zeros(2, 2, 4, 4), "text": torch.zeros(2, 1, 4)}
    sigmas = torch.tensor([80.0, 1.0, 0.1, 0.0])
    ro = rollout(policy, x, sigmas, cond, group_size=2, stochastic_steps=2, generator=g, tail_chunk=1)
    assert ro.sample.shape == (4, 2, 2, 4, 4)
    assert rng_device_guard["draws"] >= 3


def test_post_train_and_train_agm_draw_on_the_models_device(rng_device_guard, cache, tmp_path):
    for name in ("post-train", "train-agm"):
        run, _ = _stage(name, cache)
        run(tmp_path / name, False)
    assert rng_device_guard["draws"] > 10


def test_predict_actions_through_the_controller(rng_device_guard):
    policy = load_shipped_policy()

    class Zeros:  # a sentence encoder of the policy's width, without the MiniLM download
        dim = policy.vpm.cfg.cond.text_dim

        def encode(self, texts):
            return np.zeros((len(texts), self.dim), np.float32)

    ctl = PolicyController(policy, 2, Zeros(), policy.cfg.cameras, lambda task: f"do {task}", seed=0)
    assert len(ctl.generators) == 2 and all(g.device == policy_device(policy) for g in ctl.generators)
    mask = np.ones(2, bool)
    ctl.begin({}, ["open_drawer", "push_button"], mask)
    obs = {cam: np.zeros((2, 64, 64, 3), np.uint8) for cam in policy.cfg.cameras}
    obs["robot_obs"] = np.zeros((2, 15), np.float32)
    chunk = ctl.act(obs, {}, mask)
    assert chunk.shape[0] == 2 and chunk.shape[-1] == 7 and np.isfinite(chunk).all()
    assert rng_device_guard["draws"] >= 2
