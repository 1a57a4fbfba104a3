"""The tabletop's privileged-state tools (what the diagnostics in experiments/ are built on)."""

from pathlib import Path

import numpy as np
import pytest

from calvin_fixtures import fake_episode
from vampo.data.calvin import CalvinWriter
from vampo.envs.tabletop.analysis import (
    FUNNEL,
    expert_futures,
    fixture_funnel,
    layout_features,
    state_windows,
    success_by_category,
)
from vampo.envs.tabletop.scene import SCENES
from vampo.envs.tabletop.tasks import TASK_INDEX, TASKS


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


def test_state_windows_are_state_task_and_clamped_chunks(tmp_path):
    split, ep = _split(tmp_path)
    X, Y, A, n_ann = state_windows(str(split), chunk=3, layout=False)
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
    XL, YL, _, _ = state_windows(str(split), chunk=3)
    np.testing.assert_array_equal(XL[:, : X.shape[1]], X)
    np.testing.assert_array_equal(YL, Y)
    np.testing.assert_array_equal(XL[:, X.shape[1] :], np.tile(layout_features("A"), (9, 1)))


def test_layout_features_tell_scene_variants_apart():
    feats = {s: layout_features(s) for s in "ABCD"}
    assert all(f.shape == (10,) for f in feats.values())
    assert len({f.tobytes() for f in feats.values()}) == 4
    assert tuple(feats["A"][2:4]) == pytest.approx(SCENES["A"].button_xy)


def test_success_by_category_tallies_one_subtask_episodes():
    seqs = [("A", None, ("turn_on_led",)), ("A", None, ("turn_off_led",)), ("D", None, ("open_drawer",))]
    assert success_by_category(seqs, [1, 0, 1]) == (0.667, {"drawer": 1.0, "led": 0.5})


def test_oracle_replay_reproduces_the_recording_and_expert_samples_vary(tmp_path):
    """Restoring a recorded state and replaying its actions renders the recorded frames exactly;
    re-running the expert from it gives clips that start there and differ between samples."""
    from vampo.data.calvin import load_annotations, load_frame
    from vampo.envs.tabletop.generate import TabletopGenerate, generate_split

    generate_split(tmp_path, TabletopGenerate(scenes=["A"], episodes=1, chain_len=1, batch=1, seed=0),
                   encoder=_Encoder(), progress=False)  # fmt: skip
    split = tmp_path / "training"
    ann = load_annotations(split)
    (a, b), task = ann["indx"][0], ann["task"][0]
    t = int(a) + 3
    assert t + 4 <= b
    rec = np.stack([load_frame(split, t + 2 * j, ["rgb_static"])["rgb_static"] for j in range(3)])  # (3, H, W, 3)
    rep = expert_futures(split, [t], [task], num_frames=3, stride=2, samples=5, noise=0.1, seed=0, replay=True)
    assert rep.shape == (1, 1, *rec.shape) and rep.dtype == np.uint8  # replay runs once, whatever `samples`
    np.testing.assert_array_equal(rep[0, 0], rec)
    smp = expert_futures(split, [t, t], [task, task], num_frames=3, stride=2, samples=4, noise=0.1, seed=0)
    assert smp.shape == (2, 4, *rec.shape)
    np.testing.assert_array_equal(smp[:, :, 0], np.broadcast_to(rec[0], smp[:, :, 0].shape))
    assert not np.array_equal(smp[0, 0, 2], smp[0, 1, 2])  # each run draws its own speed and action noise


def _rollout(tasks, scenes, act):
    """(robot (T, N, 15), scene (T, N, 24), completed) of one-subtask episodes driven by act(state) → (N, 7)."""
    from vampo.envs.chains import run_chains
    from vampo.envs.tabletop.chains import start_state_for_task
    from vampo.envs.tabletop.env import TabletopVecEnv

    rng = np.random.default_rng(0)
    seqs = [(sc, start_state_for_task(t, sc, rng), (t,)) for t, sc in zip(tasks, scenes, strict=True)]
    env = TabletopVecEnv.for_sequences(seqs)
    rows = []

    class Ctrl:
        def begin(self, state, tasks, mask):
            self.inner = act(state, tasks)

        def act(self, obs, state, mask):
            rows.append((state["robot_obs"].copy(), state["scene_obs"].copy()))
            return self.inner(state)[:, None]

    res = run_chains(Ctrl(), seqs, env, max_steps=150, progress=False)
    return np.stack([r for r, _ in rows]), np.stack([s for _, s in rows]), [c.completed for c in res.chains], env


def test_fixture_funnel_the_expert_passes_every_stage_and_a_still_arm_none():
    from vampo.envs.tabletop.experts import TabletopExpert

    tasks = ["open_drawer", "close_drawer", "move_slider_left", "move_slider_right", "turn_on_lightbulb",
             "turn_off_lightbulb"]  # fmt: skip
    scenes = ["A", "B", "C", "D", "A", "D"]

    def expert(state, ts):
        e = TabletopExpert(scenes, rng=np.random.default_rng(0))
        e.begin(state, ts)
        return e.act

    robot, scene, done, env = _rollout(tasks, scenes, expert)
    assert done == [1] * 6
    f = fixture_funnel(tasks, robot, scene, env.layout)
    assert set(f) == set(FUNNEL) and all(f[k].all() for k in FUNNEL)

    def still(state, ts):
        return lambda st: np.tile(np.array([0, 0, 0, 0, 0, 0, -1.0]), (len(ts), 1))  # closed, not moving

    robot, scene, done, env = _rollout(tasks, scenes, still)
    f = fixture_funnel(tasks, robot, scene, env.layout)
    assert done == [0] * 6 and not any(f[k].any() for k in FUNNEL)
    with pytest.raises(ValueError, match="task category 'led' has no grasped fixture"):
        fixture_funnel(["turn_on_led"], robot[:, :1], scene[:, :1], env.layout.subset([0]))
