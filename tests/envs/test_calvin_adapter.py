"""The real-CALVIN adapter against a fake calvin_env, without CALVIN (tests/envs/test_calvin_real.py: the real one)."""

import json
import sys
import types

import numpy as np
import pytest

from vampo.envs.calvin import CalvinOracle, CalvinVecEnv, calvin_sequences, make_calvin_env
from vampo.envs.calvin.environment import Calvin, CalvinEval
from vampo.envs.chains import run_chains
from vampo.pipeline.evaluate import EvaluateConfig, evaluate

SLIDE = 0.05  # slider travel per step at a full +-1 x action in the fake env
DONE = 0.12  # the fake checker's "moved far enough" threshold


class FakeCalvinEnv:
    """PlayTableSimEnv's interface and shapes; the action's x moves the slider (scene_obs[0])."""

    def __init__(self, k: int = 0):
        self.k = k
        self.robot = np.zeros(15)
        self.scene = np.zeros(24)
        self.actions: list[np.ndarray] = []
        self.resets = 0

    def reset(self, robot_obs=None, scene_obs=None):
        self.resets += 1
        self.robot = np.zeros(15) if robot_obs is None else np.array(robot_obs, float)
        self.scene = np.zeros(24) if scene_obs is None else np.array(scene_obs, float)
        return self.get_obs()

    def step(self, action):
        assert action.shape == (7,) and action[6] in (-1, 1)  # calvin's robot asserts the gripper is +-1
        self.actions.append(action)
        self.robot[:3] += action[:3] / 50
        self.robot[14] = action[6]
        self.scene[0] += SLIDE * action[0]
        action *= 0.02  # calvin scales the row in place: the adapter must hand over a copy
        return self.get_obs(), 0, False, self.get_info()

    def get_obs(self):
        rgb = {
            "rgb_static": np.full((200, 200, 3), self.k, np.uint8),
            "rgb_gripper": np.full((84, 84, 3), self.k, np.uint8),
        }
        return {"rgb_obs": rgb, "depth_obs": {}, "robot_obs": self.robot.copy(), "scene_obs": self.scene.copy()}

    def get_info(self):
        return {"robot_info": {"uid": 1, "tcp_pos": tuple(self.robot[:3])}, "scene_info": {"slider": self.scene[0]}}

    def close(self):
        pass


class FakeTasks:
    """calvin_env.envs.tasks.Tasks' interface: the slider moved left (+x) or right by DONE."""

    def __init__(self):
        self.calls: list[tuple[float, float, set]] = []

    def _done(self, name, start, end):
        d = end["scene_info"]["slider"] - start["scene_info"]["slider"]
        return {"move_slider_left": d > DONE, "move_slider_right": d < -DONE}[name]

    def get_task_info(self, start_info, end_info):
        return {t for t in ("move_slider_left", "move_slider_right") if self._done(t, start_info, end_info)}

    def get_task_info_for_set(self, start_info, end_info, task_filter):
        self.calls.append((start_info["scene_info"]["slider"], end_info["scene_info"]["slider"], set(task_filter)))
        return {t for t in task_filter if self._done(t, start_info, end_info)}


class SliderController:
    """Pushes towards each env's current subtask; envs listed in `idle` do nothing (their chains time out)."""

    def __init__(self, n, idle=()):
        self.dir = np.zeros(n)
        self.idle = set(idle)

    def begin(self, state, tasks, mask):
        for i in np.flatnonzero(mask):
            self.dir[i] = 0.0 if i in self.idle else (1.0 if tasks[i] == "move_slider_left" else -1.0)

    def act(self, obs, state, mask):
        a = np.zeros((len(self.dir), 2, 7), np.float32)  # K = 2
        a[:, :, 0] = self.dir[:, None]
        a[:, :, 6] = 0.3  # snapped to +1 by the adapter
        return a


def _env(n):
    return CalvinVecEnv([FakeCalvinEnv(k) for k in range(n)], CalvinOracle(FakeTasks()))


def _seq(chain, slider=0.0):
    scene = np.zeros(24)
    scene[0] = slider
    return ("D", {"robot_obs": np.zeros(15), "scene_obs": scene}, tuple(chain))


def test_observation_mapping_shapes_and_dtypes():
    env = _env(3)
    st = {"robot_obs": np.arange(45.0).reshape(3, 15), "scene_obs": np.ones((3, 24))}
    obs = env.reset(states=st)
    assert obs["rgb_static"].shape == (3, 200, 200, 3) and obs["rgb_static"].dtype == np.uint8
    assert obs["rgb_gripper"].shape == (3, 84, 84, 3) and obs["rgb_gripper"].dtype == np.uint8
    assert obs["robot_obs"].shape == (3, 15) and obs["robot_obs"].dtype == np.float32
    assert obs["scene_obs"].shape == (3, 24) and obs["scene_obs"].dtype == np.float32
    assert [int(obs["rgb_static"][i, 0, 0, 0]) for i in range(3)] == [0, 1, 2]  # env order kept
    np.testing.assert_array_equal(obs["robot_obs"][1], np.arange(15.0, 30.0))
    state = env.get_state()
    assert set(state) == {"robot_obs", "scene_obs", "info"} and state["info"].dtype == object
    assert state["info"].shape == (3,) and state["info"][2]["robot_info"]["uid"] == 1
    assert env.render().shape == (3, 200, 200, 3)


def test_envs_step_in_lockstep_with_their_own_rows():
    env = _env(3)
    env.reset(states={"robot_obs": np.zeros((3, 15)), "scene_obs": np.zeros((3, 24))})
    a = np.zeros((3, 7), np.float32)
    a[:, 0] = [0.5, -0.25, 2.0]  # 2.0 is clipped to 1
    a[:, 6] = [0.7, -0.2, 0.0]  # snapped: > 0 opens (+1), else closes (-1)
    for _ in range(2):
        obs = env.step(a)
    assert [len(e.actions) for e in env.envs] == [2, 2, 2]
    np.testing.assert_allclose(obs["scene_obs"][:, 0], 2 * SLIDE * np.array([0.5, -0.25, 1.0]), rtol=1e-6)
    np.testing.assert_array_equal(obs["robot_obs"][:, 14], [1, -1, -1])
    assert a[0, 0] == pytest.approx(0.5)  # the caller's actions are not modified by calvin's in-place scaling
    with pytest.raises(ValueError, match=r"\(3, 7\)"):
        env.step(np.zeros((2, 7)))
    # set_state resets only the listed envs; the others keep their state
    env.set_state({"robot_obs": np.zeros((1, 15)), "scene_obs": np.full((1, 24), 0.5)}, indices=[1])
    s = env.get_state()["scene_obs"][:, 0]
    assert s[1] == 0.5 and s[0] == pytest.approx(2 * SLIDE * 0.5) and env.envs[0].resets == 1


def test_oracle_success_and_tasks_completed():
    env = _env(2)
    env.reset(states={"robot_obs": np.zeros((2, 15)), "scene_obs": np.zeros((2, 24))})
    start = env.get_state()
    for _ in range(3):
        env.step(np.tile([[1, 0, 0, 0, 0, 0, 1]], (2, 1)).astype(np.float32))
    now = env.get_state()
    ok = env.oracle.success(start, now, ["move_slider_left", "move_slider_right"])
    np.testing.assert_array_equal(ok, [True, False])
    assert not env.oracle.success(start, now, [None, None]).any()
    one = {k: v[:1] for k, v in start.items()}, {k: v[:1] for k, v in now.items()}
    assert env.oracle.tasks_completed(*one) == {"move_slider_left"}
    with pytest.raises(ValueError, match="info"):
        env.oracle.success({"robot_obs": start["robot_obs"]}, now, ["move_slider_left"] * 2)


def test_run_chains_counts_the_oracles_successes_and_carries_start_info():
    # chain 0: left, left, right — all done; chain 1: left, then an idle env times out on "right"
    seqs = [_seq(["move_slider_left", "move_slider_left", "move_slider_right"]), _seq(["move_slider_left"] * 3)]
    env = _env(2)
    ctrl = SliderController(2)
    res = run_chains(ctrl, seqs, env, max_steps=10, progress=False, record=1)
    steps_per_task = int(np.floor(DONE / SLIDE)) + 1  # 3 steps of +0.05 pass 0.12
    assert [c.completed for c in res.chains] == [3, 3]
    # each subtask took the full 3 steps: its start `info` was the state when the previous one succeeded
    # (were the chain's first info kept, the second "left" would succeed at its first step)
    assert res.chains[0].steps == [steps_per_task] * 3
    assert res.summary["avg_len"] == pytest.approx(3.0)
    assert len(res.videos) == 1 and res.videos[0].shape[1:] == (200, 200, 3)
    starts = {round(s, 6) for s, _, f in env.oracle.tasks.calls if f == {"move_slider_right"}}
    assert starts == {round(2 * steps_per_task * SLIDE, 6)}  # "right" was judged from where the 2nd "left" ended

    env = _env(2)
    res = run_chains(SliderController(2, idle=[1]), seqs[:1] * 2, env, max_steps=10, progress=False)
    assert [c.completed for c in res.chains] == [3, 0]
    assert res.chains[1].steps == [10]
    assert res.per_task["move_slider_left"] == {"attempts": 3, "successes": 2, "success_rate": pytest.approx(2 / 3)}
    with pytest.raises(ValueError, match="one env per sequence"):
        run_chains(SliderController(3), seqs[:1] * 3, env, progress=False)


def test_held_envs_are_not_stepped_and_the_chains_stay_the_same():
    """hold: an env whose chunk ran out is not stepped while the others finish theirs; the chains are unchanged."""
    seqs = [_seq(["move_slider_left", "move_slider_right", "move_slider_left"]), _seq(["move_slider_right"] * 3)]
    runs = {}
    for hold in (False, True):
        env = _env(2)
        res = run_chains(SliderController(2, idle=[1]), seqs, env, max_steps=10, progress=False, hold=hold)
        runs[hold] = ([(c.completed, c.steps) for c in res.chains], [len(e.actions) for e in env.envs])
    assert runs[True][0] == runs[False][0] == [(3, [3, 3, 3]), (0, [10])]
    # held, env 0 steps only its own 9 steps (without holding it steps on, unjudged, until env 1's chain ends)
    assert runs[True][1] == [9, 10] and runs[False][1] == [10, 10]
    with pytest.raises(ValueError, match="moving"):
        _env(2).step(np.zeros((2, 7)), np.array([True]))


def test_evaluate_calvin_writes_the_run_folder(tmp_path):
    seqs = [_seq(["move_slider_left", "move_slider_right"])] * 3
    cfg = EvaluateConfig(policy="random", record=1, env=CalvinEval(dataset_path="unused", num_chains=3, chain_len=2,
                                                                   batch=2, max_steps=4))  # fmt: skip
    res = evaluate(cfg, tmp_path / "run", progress=False, environment=Calvin(_env(2), seqs))
    assert res["num_chains"] == 3 and res["benchmark"] == "calvin" and len(res["chains"]) == 3
    tmp_path = tmp_path / "run"
    assert (tmp_path / "config.yaml").is_file() and (tmp_path / "videos" / "chain_00.gif").is_file()
    assert json.loads((tmp_path / "results.json").read_text())["avg_len"] == res["avg_len"]
    assert "avg_len" in json.loads((tmp_path / "metrics.jsonl").read_text().splitlines()[-1])


class FakePolicy:
    cfg = types.SimpleNamespace(cameras=("rgb_static", "rgb_gripper"))

    def predict_actions(self, batch, lang, generator):
        assert batch["rgb_static"].shape[1:] == (200, 200, 3) and batch["rgb_gripper"].shape[1:] == (84, 84, 3)
        a = np.zeros((len(lang), 3, 7), np.float32)
        a[:, :, 0] = np.sign(lang[:, :1])  # the fake encoder's sentence sign says the direction
        return a


class FakeEncoder:
    dim = 2

    def __init__(self):
        self.seen: list[str] = []

    def encode(self, sentences):
        self.seen += sentences
        return np.array([[1.0, 0.0] if "left" in s else [-1.0, 0.0] for s in sentences], np.float32)


def test_evaluate_calvin_instructs_the_policy_with_calvins_sentences(tmp_path):
    ann = {"move_slider_left": "push the sliding door to the left side", "move_slider_right": "slide the door right"}
    enc = FakeEncoder()
    cfg = EvaluateConfig(policy="given", env=CalvinEval(num_chains=2, chain_len=2, batch=2, max_steps=6))
    seqs = [_seq(["move_slider_left", "move_slider_right"])] * 2
    res = evaluate(cfg, tmp_path, policy=FakePolicy(), encoder=enc, progress=False,
                   environment=Calvin(_env(2), seqs, ann))  # fmt: skip
    assert res["avg_len"] == pytest.approx(2.0)
    assert set(enc.seen) == set(ann.values())


def _hide_calvin(monkeypatch):
    for mod in ("calvin_env", "calvin_env.envs", "calvin_env.envs.play_table_env", "calvin_agent",
                "calvin_agent.evaluation", "calvin_agent.evaluation.multistep_sequences"):  # fmt: skip
        monkeypatch.setitem(sys.modules, mod, None)  # None in sys.modules makes `import` fail


def test_missing_calvin_gives_the_install_instructions(monkeypatch, tmp_path):
    _hide_calvin(monkeypatch)
    with pytest.raises(ImportError, match=r"pip install --no-deps -e PATH/TO/calvin_env") as e:
        make_calvin_env(tmp_path, 1)
    msg = str(e.value)
    assert "pip install -e '.[calvin]'" in msg and "calvin_env.pth" in msg and "docs/calvin.md" in msg
    from vampo.cli import main

    # the CLI prints the message (exit 2, no traceback) for evaluation and for data generation
    assert main(["evaluate", "--env", "calvin", "--out", str(tmp_path / "e"), "policy=random"]) == 2
    assert main(["data", "generate", "--env", "calvin", "--out", str(tmp_path / "d")]) == 2
    assert not (tmp_path / "e").exists() and not (tmp_path / "d" / "training").exists()


def test_without_calvin_agent_the_sequences_are_vampos(monkeypatch):
    _hide_calvin(monkeypatch)
    from vampo.envs.calvin.adapter import sequence_source

    out = calvin_sequences(3)
    assert sequence_source() == "vampo" and len(out) == 3 and all(len(c) == 5 for _, _, c in out)
    assert out[0][1]["robot_obs"].shape == (15,) and out[0][1]["scene_obs"].shape == (24,)
    full = calvin_sequences(1000)
    assert [c for _, _, c in out] == [c for _, _, c in full[:3]]  # n chains: the first n of CALVIN's 1000
    assert out[0][2][0] == "rotate_blue_block_right"  # CALVIN's first evaluation chain
    long = calvin_sequences(4, chain_len=10, seed=2)
    assert all(len(c) == 10 for _, _, c in long)
    assert [c for _, _, c in long] == [c for _, _, c in calvin_sequences(4, chain_len=10, seed=2)]
    picked = calvin_sequences(5, seed=7)  # another seed: 5 of the 1000 at random
    assert all(c in [f for _, _, f in full] for _, _, c in picked)


def test_dataset_env_config_keeps_static_and_gripper_cameras(tmp_path):
    pytest.importorskip("omegaconf")
    from vampo.envs.calvin.sim import dataset_env_config

    with pytest.raises(FileNotFoundError, match="merged_config.yaml"):
        dataset_env_config(tmp_path / "validation")
    (tmp_path / "validation" / ".hydra").mkdir(parents=True)
    (tmp_path / "validation" / ".hydra" / "merged_config.yaml").write_text(
        "cameras: {static: {width: 200}, gripper: {width: 84}, tactile: {width: 120}}\n"
        "env: {cameras: '${cameras}', use_egl: true}\n"
    )
    env = dataset_env_config(tmp_path / "validation", use_egl=False)
    assert set(env.cameras) == {"static", "gripper"} and env.use_egl is False  # tactile needs tacto: dropped
    (tmp_path / "validation" / ".hydra" / "merged_config.yaml").write_text("cameras: {}\n")
    with pytest.raises(ValueError, match="no 'env' section"):
        dataset_env_config(tmp_path / "validation")


def test_calvin_sequences_uses_calvins_list_and_initial_states(monkeypatch):
    seqs = types.ModuleType("calvin_agent.evaluation.multistep_sequences")
    utils = types.ModuleType("calvin_agent.evaluation.utils")
    conditions = [{"slider": "left", "led": i % 2} for i in range(1000)]
    seqs.get_sequences = lambda n=1000, num_workers=None: [
        (conditions[i], ("open_drawer", "turn_on_led", "move_slider_right", "lift_red_block_table", "stack_block"))
        for i in range(n)
    ]
    utils.get_env_state_for_initial_condition = lambda c: (np.full(15, c["led"]), np.full(24, 0.28))
    monkeypatch.setitem(sys.modules, "calvin_agent.evaluation.multistep_sequences", seqs)
    monkeypatch.setitem(sys.modules, "calvin_agent.evaluation.utils", utils)
    out = calvin_sequences(4, chain_len=3)
    assert len(out) == 4 and out[0][0] == "D" and out[0][2] == ("open_drawer", "turn_on_led", "move_slider_right")
    assert out[1][1]["robot_obs"].shape == (15,) and out[1][1]["robot_obs"][0] == 1
    assert out[1][1]["scene_obs"].shape == (24,)
    other = calvin_sequences(4, seed=3)
    assert len(other) == 4 and len(other[0][2]) == 5
    with pytest.raises(ValueError, match="chain_len"):
        calvin_sequences(4, chain_len=11)


def test_start_observations_reuse_batch_envs():
    ann = {"move_slider_left": "push the door left", "move_slider_right": "push the door right"}
    seqs = [_seq(["move_slider_left"], slider=0.1 * i) for i in range(3)]
    env = _env(2)
    obs, texts = Calvin(env, seqs, ann).start_observations(CalvinEval(num_chains=3, batch=2), 3)
    assert obs["rgb_static"].shape == (3, 200, 200, 3) and obs["scene_obs"].shape == (3, 24)
    np.testing.assert_allclose(obs["scene_obs"][:, 0], [0.0, 0.1, 0.2], atol=1e-6)  # each chain's own start
    assert texts == ["push the door left"] * 3 and [e.resets for e in env.envs] == [2, 1]
