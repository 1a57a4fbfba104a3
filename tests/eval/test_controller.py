"""PolicyController: executing part of a chunk, and the feature-shuffle diagnostic."""

import numpy as np
import pytest
import torch

from vampo.eval.controller import PolicyController, chain_seed, derangement
from vampo.models.assets import load_shipped_policy


class Zeros:
    dim = 384

    def encode(self, texts):
        return np.zeros((len(texts), self.dim), np.float32)


def test_derangement_moves_every_index():
    rng = np.random.default_rng(0)
    for n in (2, 3, 7, 50):
        for _ in range(20):
            order = derangement(n, rng)
            assert sorted(order) == list(range(n)) and (order != np.arange(n)).all()
    assert derangement(1, rng).tolist() == [0]


class Recorder:
    """A policy whose chunk says which env's features it acted on: action[i, :, 0] = feature_order[i]."""

    cfg = type("Cfg", (), {"cameras": ("rgb_static",)})()

    def __init__(self):
        self.orders = []

    def parameters(self):
        return iter(())

    def predict_actions(self, obs, lang, generator, feature_order=None):
        b = obs["rgb_static"].shape[0]
        order = torch.arange(b) if feature_order is None else torch.as_tensor(feature_order)
        self.orders.append(order.tolist())
        out = torch.zeros(b, 10, 7)
        out[..., 0] = order[:, None].float()
        return out


def test_execute_and_shuffle():
    pol = Recorder()
    obs = {"rgb_static": np.zeros((4, 8, 8, 3), np.uint8)}
    mask = np.ones(4, bool)
    ctl = PolicyController(pol, 4, Zeros(), ("rgb_static",), str, seed=0, execute=3)
    ctl.begin({}, ["a"] * 4, mask)
    chunk = ctl.act(obs, {}, mask)
    assert chunk.shape == (4, 3, 7)  # only the first 3 actions are handed to the env's chunk queue
    assert chunk[:, 0, 0].tolist() == [0, 1, 2, 3]  # no shuffle: every env acts on its own features

    ctl = PolicyController(pol, 4, Zeros(), ("rgb_static",), str, seed=0, shuffle_features=True)
    ctl.begin({}, ["a"] * 4, mask)
    chunk = ctl.act(obs, {}, mask)
    assert chunk.shape == (4, 10, 7)
    assert (chunk[:, 0, 0] != np.arange(4)).all()  # each env acted on another env's features
    with pytest.raises(ValueError, match="execute"):
        PolicyController(pol, 4, Zeros(), ("rgb_static",), str, execute=-1)


def test_feature_order_permutes_only_the_features():
    policy = load_shipped_policy().eval()
    cams = policy.cfg.cameras
    rng = np.random.default_rng(0)
    obs = {c: rng.integers(0, 255, (3, 64, 64, 3), dtype=np.uint8) for c in cams}
    obs["robot_obs"] = rng.normal(size=(3, 15)).astype(np.float32)
    lang = np.zeros((3, 384), np.float32)

    def run(order=None):
        return policy.predict_actions(obs, lang, torch.Generator().manual_seed(0), feature_order=order)

    assert torch.equal(run(), run(torch.arange(3)))
    assert not torch.equal(run(), run(torch.tensor([1, 2, 0])))


def test_bf16_features_are_close_and_the_heads_stay_fp32():
    policy = load_shipped_policy().eval()
    rng = np.random.default_rng(1)
    obs = {c: rng.integers(0, 255, (3, 64, 64, 3), dtype=np.uint8) for c in policy.cfg.cameras}
    first = policy.encode_observation(obs)
    tokens, _ = policy.text(np.zeros((3, 384), np.float32))
    ref = policy.features(first, tokens, torch.Generator().manual_seed(0))
    low = policy.features(first, tokens, torch.Generator().manual_seed(0), autocast=torch.bfloat16)
    assert low.dtype == torch.float32 and ((low - ref).abs().mean() / ref.abs().mean()) < 0.02
    obs["robot_obs"] = np.zeros((3, 15), np.float32)
    ctl = PolicyController(policy, 3, Zeros(), policy.cfg.cameras, str, seed=0, feature_dtype="bf16")
    ctl.begin({}, ["a"] * 3, np.ones(3, bool))
    assert np.isfinite(ctl.act(obs, {}, np.ones(3, bool))).all()
    with pytest.raises(ValueError, match="feature_dtype"):
        PolicyController(policy, 3, Zeros(), policy.cfg.cameras, str, feature_dtype="fp16")


def test_each_chain_draws_its_own_noise_whatever_its_batch():
    """Env i of a batch starting at chain `first` draws from chain first+i's generator: its chunk is the same alone,
    beside other envs, or in another batch layout — so policies evaluated on the same chains meet the same noise."""
    policy = load_shipped_policy().eval()
    rng = np.random.default_rng(2)
    obs = {c: rng.integers(0, 255, (3, 64, 64, 3), dtype=np.uint8) for c in policy.cfg.cameras}
    obs["robot_obs"] = rng.normal(size=(3, 15)).astype(np.float32)
    tasks = ["open_drawer", "turn_on_led", "move_slider_left"]

    def chunks(n, first, rows, mask_rows):
        part = {k: v[rows] for k, v in obs.items()}
        ctl = PolicyController(policy, n, Zeros(), policy.cfg.cameras, str, seed=4, first=first)
        ctl.begin({}, [tasks[r] for r in rows], np.ones(n, bool))
        mask = np.zeros(n, bool)
        mask[mask_rows] = True
        return ctl.act(part, {}, mask)

    whole = chunks(3, 0, [0, 1, 2], [0, 1, 2])
    assert np.allclose(chunks(2, 1, [1, 2], [0, 1]), whole[1:], atol=1e-5)  # chains 1, 2 as a batch of their own
    assert np.allclose(chunks(3, 0, [0, 1, 2], [2])[2], whole[2], atol=1e-5)  # chain 2 asking alone
    assert not np.allclose(chunks(2, 0, [1, 2], [0, 1]), whole[1:], atol=1e-3)  # other chains' seeds: other noise
    assert len({chain_seed(0, c) for c in range(1000)} | {chain_seed(1, 0)}) == 1001
