"""The logic inside benchmark scripts that is not a timing: the ceiling's windows, layout and controller, the
budget benchmark's state head, the latent control's tokens and head, nearest_motion, the oracle's rollouts."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from calvin_fixtures import fake_episode
from vampo.data.calvin import CalvinWriter
from vampo.envs.tabletop.scene import SCENES
from vampo.envs.tabletop.tasks import TASK_INDEX, TASKS

ROOT = Path(__file__).resolve().parents[1]


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class _Encoder:
    dim = 384

    def encode(self, texts):
        return np.zeros((len(texts), 384), np.float32)


def _split(tmp_path: Path) -> tuple[Path, dict[str, np.ndarray]]:
    ep = fake_episode(9, np.random.default_rng(0))
    w = CalvinWriter(tmp_path / "training")
    w.add_episode(ep, [(0, 4, "open the drawer", "open_drawer"), (5, 8, "turn on the led", "turn_on_led")], "A")
    w.flush(_Encoder())
    return tmp_path / "training", ep


def test_ceiling_windows_are_state_task_and_clamped_chunks(tmp_path):
    ceiling = _script("imitation_ceiling")
    split, ep = _split(tmp_path)
    X, Y, A, n_ann = ceiling.load_windows(str(split), chunk=3, layout=False)
    assert n_ann == 2 and X.dtype == Y.dtype == np.float32
    assert X.shape == (5 + 4, 15 + 24 + len(TASKS)) and Y.shape == (9, 3 * 7)
    assert A.tolist() == [0] * 5 + [1] * 4
    # frame 7 of the second subtask (frames 5..8): its chunk is actions 7, 8, 8 — clamped at the subtask's end
    row = 5 + 2
    np.testing.assert_allclose(X[row, :15], ep["robot_obs"][7], rtol=1e-6)
    np.testing.assert_allclose(X[row, 15:39], ep["scene_obs"][7], rtol=1e-6)
    assert X[row, 39:].argmax() == TASK_INDEX["turn_on_led"] and X[row, 39:].sum() == 1
    np.testing.assert_allclose(Y[row].reshape(3, 7), ep["rel_actions"][[7, 8, 8]], rtol=1e-6)
    # a chunk never crosses into the next subtask: frame 4 is the first subtask's last
    np.testing.assert_allclose(Y[4].reshape(3, 7), ep["rel_actions"][[4, 4, 4]], rtol=1e-6)
    # with the layout (default), every window also carries where its episode's scene variant put the fixtures
    XL, YL, _, _ = ceiling.load_windows(str(split), chunk=3)
    np.testing.assert_array_equal(XL[:, : X.shape[1]], X)
    np.testing.assert_array_equal(YL, Y)
    np.testing.assert_array_equal(XL[:, X.shape[1] :], np.tile(ceiling.layout_features("A"), (9, 1)))


def test_layout_features_tell_scene_variants_apart():
    ceiling = _script("imitation_ceiling")
    feats = {s: ceiling.layout_features(s) for s in "ABCD"}
    assert all(f.shape == (10,) for f in feats.values())
    assert len({f.tobytes() for f in feats.values()}) == 4
    assert tuple(feats["A"][2:4]) == pytest.approx(SCENES["A"].button_xy)


def test_ceiling_controller_executes_a_prefix_with_a_binary_gripper():
    ceiling = _script("imitation_ceiling")
    d = 15 + 24 + len(TASKS)
    net = torch.nn.Linear(d, 4 * 7)
    ctrl = ceiling.StateController(net, torch.zeros(d), torch.ones(d), chunk=4, execute=2, scenes=["A"] * 3,
                                   layout=False)  # fmt: skip
    ctrl.begin(None, ["open_drawer", None, "turn_on_led"], np.array([True, False, True]))
    assert ctrl.onehot[0, TASK_INDEX["open_drawer"]] == 1 and ctrl.onehot[1].sum() == 0
    state = {"robot_obs": np.ones((3, 15)), "scene_obs": np.zeros((3, 24))}
    a = ctrl.act(None, state, np.ones(3, bool))
    assert a.shape == (3, 2, 7)
    assert set(np.unique(a[..., 6])) <= {-1.0, 1.0}
    # with the layout the net reads 10 more inputs: the scene variant's fixture coordinates
    net = torch.nn.Linear(d + 10, 4 * 7)
    ctrl = ceiling.StateController(net, torch.zeros(d + 10), torch.ones(d + 10), 4, 2, scenes=["A", "B", "D"])
    ctrl.begin(None, ["open_drawer"] * 3, np.ones(3, bool))
    assert ctrl.act(None, state, np.ones(3, bool)).shape == (3, 2, 7)
    np.testing.assert_array_equal(ctrl.layout[2], ceiling.layout_features("D"))


def test_success_by_category_tallies_one_subtask_episodes():
    ceiling = _script("imitation_ceiling")
    seqs = [("A", None, ("turn_on_led",)), ("A", None, ("turn_off_led",)), ("D", None, ("open_drawer",))]
    assert ceiling.success_by_category(seqs, [1, 0, 1]) == (0.667, {"drawer": 1.0, "led": 0.5})


def test_budget_head_trains_on_state_and_acts_in_closed_loop_shapes():
    budget = _script("agm_budget")
    n = 6
    state, robot = torch.randn(n, 10 + 24), torch.randn(n, 15)
    head = budget.StateHead(state, robot)
    goal = torch.randn(n, 384)
    loss = head.agm.loss(torch.rand(n, 10, 7) * 2 - 1, head.cond(state, goal, robot))
    loss.backward()
    assert torch.isfinite(loss) and head.token.weight.grad is not None
    torch.testing.assert_close(head.mu, state.mean(0))
    ctrl = budget.HeadController(head, ["A", "D"], _Encoder(), seed=0)
    ctrl.begin(None, ["turn_on_led", "open_drawer"], np.array([True, True]))
    a = ctrl.act(None, {"robot_obs": np.zeros((2, 15)), "scene_obs": np.zeros((2, 24))}, np.ones(2, bool))
    assert a.shape == (2, 10, 7) and set(np.unique(a[..., 6])) <= {-1.0, 1.0}
    assert np.abs(a).max() <= 1.0


def test_nearest_motion_takes_the_same_task_window_of_another_episode():
    nearest_motion = _script("vpm_heldout").nearest_motion

    def win(first: float, step: float, task: str, episode: int) -> dict:
        lat = first + step * torch.arange(3.0)[:, None, None, None].expand(3, 1, 2, 2)  # (F, C, h, w)
        return {"latents": lat, "task": task, "episode": torch.tensor(episode)}

    bank = [win(0.0, 1.0, "a", 0), win(0.1, 2.0, "a", 1), win(5.0, 3.0, "a", 2), win(0.3, 9.0, "b", 1)]
    query = win(0.05, 0.0, "a", 0)
    # held-out query: nearest first frame among task "a" is episode 0's (0.0), its motion +1 per frame
    held = nearest_motion([query], bank, same_split=False)[0]
    assert torch.allclose(held[:, 0, 0, 0], torch.tensor([0.05, 1.05, 2.05]))
    # training query of episode 0: its own episode is excluded → episode 1's window (motion +2 per frame)
    train = nearest_motion([query], bank, same_split=True)[0]
    assert torch.allclose(train[:, 0, 0, 0], torch.tensor([0.05, 2.05, 4.05]))
    # a task the bank lacks falls back to the nearest first frame of any task
    other = nearest_motion([win(0.0, 0.0, "c", 3)], bank, same_split=True)[0]
    assert torch.allclose(other[:, 0, 0, 0], torch.tensor([0.0, 1.0, 2.0]))


def test_latent_tokens_keep_every_value_of_each_cell():
    lat = _script("agm_latents").latent_tokens
    z = torch.arange(2 * 4 * 8 * 8, dtype=torch.float32).reshape(2, 4, 8, 8)  # (B, C, h, w)
    tok = lat(z)  # (B, (8/4)², 4·4²)
    assert tok.shape == (2, 4, 64)
    # token 1 is cell (row 0, col 1): channel c, offset (i, j) → value z[b, c, i, 4 + j]
    torch.testing.assert_close(tok[1, 1].reshape(4, 4, 4), z[1, :, 0:4, 4:8])


def test_latent_head_trains_and_acts_through_the_policy_controller():
    mod = _script("agm_latents")
    from vampo.eval.closed_loop import PolicyController
    from vampo.models.presets import TINY_VPM
    from vampo.models.text import build_text_encoder
    from vampo.models.vae import build_vae

    head = mod.LatentHead(64, torch.randn(8, 15))
    tokens, goal, robot = torch.randn(3, 32, 64), torch.randn(3, 384), torch.randn(3, 15)
    loss = head.agm.loss(torch.rand(3, 10, 7) * 2 - 1, head.cond(tokens, goal, robot))
    loss.backward()
    assert torch.isfinite(loss) and all(p.grad is not None for p in head.video_former.parameters())
    c = TINY_VPM.cond
    text = build_text_encoder(c.text_encoder, c.text_dim, c.text_tokens)
    policy = mod.LatentPolicy(head.eval(), build_vae(TINY_VPM.vae).eval(), text)
    ctrl = PolicyController(policy, 2, _Encoder(), policy.cfg.cameras)
    ctrl.begin(None, ["turn_on_led", "open_drawer"], np.ones(2, bool))
    obs = {"rgb_static": np.zeros((2, 64, 64, 3), np.uint8), "rgb_gripper": np.zeros((2, 32, 32, 3), np.uint8),
           "robot_obs": np.zeros((2, 15), np.float32)}  # fmt: skip
    a = ctrl.act(obs, None, np.ones(2, bool))
    assert a.shape == (2, 10, 7) and set(np.unique(a[..., 6])) <= {-1.0, 1.0}


def test_oracle_replay_reproduces_the_recording_and_expert_samples_vary(tmp_path):
    """vpm_oracle: restoring a recorded state and replaying its actions renders the recorded frames exactly;
    re-running the expert from it gives clips that start there and differ between samples."""
    from vampo.data.calvin import load_annotations, load_frame
    from vampo.data.generate import GenerateConfig, generate_split

    oracle = _script("vpm_oracle")
    generate_split(tmp_path, GenerateConfig(scenes=["A"], episodes=1, chain_len=1, batch=1, seed=0),
                   encoder=_Encoder(), progress=False)  # fmt: skip
    split = tmp_path / "training"
    ann = load_annotations(split)
    (a, b), task = ann["indx"][0], ann["task"][0]
    t = int(a) + 3
    assert t + 4 <= b
    rec = np.stack([load_frame(split, t + 2 * j, ["rgb_static"])["rgb_static"] for j in range(3)])  # (3, H, W, 3)
    rep = oracle.expert_futures(split, [t], [task], num_frames=3, stride=2, samples=5, noise=0.1, seed=0, replay=True)
    assert rep.shape == (1, 1, *rec.shape) and rep.dtype == np.uint8  # replay runs once, whatever `samples`
    np.testing.assert_array_equal(rep[0, 0], rec)
    smp = oracle.expert_futures(split, [t, t], [task, task], num_frames=3, stride=2, samples=4, noise=0.1, seed=0)
    assert smp.shape == (2, 4, *rec.shape)
    np.testing.assert_array_equal(smp[:, :, 0], np.broadcast_to(rec[0], smp[:, :, 0].shape))
    assert not np.array_equal(smp[0, 0, 2], smp[0, 1, 2])  # each run draws its own speed and action noise


def test_static_moving_l1_splits_future_values_by_how_far_they_move():
    split = _script("vpm_heldout").static_moving_l1
    x0 = torch.zeros(1, 3, 1, 1, 2)  # (N, F, C, h, w): value 0 stays, value 1 moves by 0.5 then 1.0
    x0[0, 1, 0, 0, 1], x0[0, 2, 0, 0, 1] = 0.5, 1.0
    pred = x0.clone()
    pred[0, 1:, 0, 0, 0] = torch.tensor([0.1, 0.3])  # static errors 0.1, 0.3
    pred[0, 1:, 0, 0, 1] = 0.0  # copying: moving errors 0.5, 1.0
    pred[0, 0] = 9.0  # frame 0 is not scored
    assert split(pred, x0, 0.02) == {"static": 0.2, "moving": 0.75}
