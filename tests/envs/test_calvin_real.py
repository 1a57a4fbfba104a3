"""The adapter, the experts and data generation against the real calvin_env (skipped when it is not installed).

`./run test-calvin` runs these with calvin_env from ../shared/calvin_env (docs/calvin.md); CI does when the copy
exists. Every simulator here runs without cameras unless the test looks at images, so the file takes about a minute.
"""

import importlib.util

import numpy as np
import pytest

if importlib.util.find_spec("calvin_env") is None:
    pytest.skip("calvin_env is not importable (see docs/calvin.md; ./run test-calvin installs it)",
                allow_module_level=True)  # fmt: skip

from vampo.data.check import check_split  # noqa: E402
from vampo.envs.calvin import CalvinOracle, calvin_sequences, make_calvin_env  # noqa: E402
from vampo.envs.calvin import sequences as S  # noqa: E402
from vampo.envs.calvin.environment import Calvin, CalvinEval  # noqa: E402
from vampo.envs.calvin.generate import CalvinGenerate, generate_split  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore")


@pytest.fixture(scope="module")
def env():
    e = make_calvin_env(None, 1, scene="D", cameras_on=True, processes=False)
    yield e
    e.close()


def _start(i=0):
    _, state, chain = calvin_sequences(i + 1)[i]
    return {k: v[None] for k, v in state.items()}, chain


def test_reset_to_calvins_start_state_renders_both_cameras(env):
    env.cameras_on = True
    state, _ = _start()
    obs = env.reset(states=state)
    assert obs["rgb_static"].shape == (1, 200, 200, 3) and obs["rgb_static"].dtype == np.uint8
    assert obs["rgb_gripper"].shape == (1, 84, 84, 3) and obs["rgb_gripper"].dtype == np.uint8
    assert obs["rgb_static"].std() > 10 and obs["rgb_gripper"].std() > 10  # a rendered scene, not a blank
    assert obs["robot_obs"].shape == (1, 15) and obs["scene_obs"].shape == (1, 24)
    np.testing.assert_allclose(obs["scene_obs"][0], state["scene_obs"][0], atol=5e-3)  # the start state as set
    np.testing.assert_allclose(obs["robot_obs"][0, :3], state["robot_obs"][0, :3], atol=5e-3)
    np.testing.assert_array_equal(env.render(), obs["rgb_static"])
    info = env.get_state()["info"][0]
    assert {"robot_info", "scene_info"} <= set(info) and set(info["scene_info"]["lights"]) == {"lightbulb", "led"}


def test_relative_actions_and_the_gripper(env):
    env.cameras_on = False
    state, _ = _start()
    env.reset(states=state)
    target = env.get_state()["sim"][0]["target_pos"].copy()
    a = np.array([[0.5, 0, 0, 0, 0, 0, -0.3]], np.float32)  # +x at half speed, gripper closes (≤ 0 → −1)
    for _ in range(5):
        obs = env.step(a)
    st = env.get_state()
    # calvin_env integrates rel_actions into its IK target: 0.5 · 0.02 m per step (max_rel_pos)
    np.testing.assert_allclose(st["sim"][0]["target_pos"] - target, [0.05, 0, 0], atol=1e-9)
    assert a[0, 0] == 0.5 and obs["robot_obs"][0, 14] == -1  # the caller's row is untouched; last gripper action
    assert obs["robot_obs"][0, 0] > state["robot_obs"][0, 0] + 0.02  # the arm follows the target


def test_the_oracle_is_calvins_task_checker(env):
    from calvin_env.envs.tasks import Tasks

    assert isinstance(env.oracle.tasks, Tasks) and len(env.oracle.tasks.tasks) == 34
    state, _ = _start()
    scene = state["scene_obs"].copy()
    scene[0, 0], scene[0, 5] = 0.0, 0.0  # slider right, LED off
    env.set_state({"robot_obs": state["robot_obs"], "scene_obs": scene})
    start = env.get_state()
    scene[0, 0], scene[0, 5] = 0.28, 1.0  # slider moved 0.28 to the left, LED on
    env.set_state({"robot_obs": state["robot_obs"], "scene_obs": scene})
    now = env.get_state()
    ok = [env.oracle.success(start, now, [t])[0] for t in ("move_slider_left", "move_slider_right", "turn_on_led",
                                                           "turn_off_led", "open_drawer")]  # fmt: skip
    assert ok == [True, False, True, False, False]
    assert env.oracle.tasks_completed(start, now) == {"move_slider_left", "turn_on_led"}


def test_experts_do_the_articulated_tasks_by_calvins_oracle(env):
    out = Calvin(vec_env=env).evaluate(CalvinEval(tasks=["articulated"], episodes_per_task=1), "expert", seed=0,
                                       progress=False)  # fmt: skip
    assert out.metric == "episodes" and len(out.per_task) == 8
    assert {t: r["successes"] for t, r in out.per_task.items()} == {t: 1 for t in out.per_task}
    random = Calvin(vec_env=env).evaluate(CalvinEval(num_chains=1, max_steps=60), "random", seed=0, progress=False)
    assert random.metric == "chains" and random.summary["num_chains"] == 1


def test_worker_processes_step_like_one_local_env():
    state, _ = _start(3)
    two = make_calvin_env(None, 2, scene="D", cameras_on=False, processes=True)
    one = make_calvin_env(None, 1, scene="D", cameras_on=False, processes=False)
    try:
        both = {k: np.repeat(v, 2, axis=0) for k, v in state.items()}
        two.reset(states=both)
        one.reset(states=state)
        rng = np.random.default_rng(0)
        for _ in range(15):
            a = rng.uniform(-1, 1, (1, 7)).astype(np.float32)
            o2, o1 = two.step(np.repeat(a, 2, axis=0)), one.step(a)
        np.testing.assert_allclose(o2["robot_obs"][0], o2["robot_obs"][1], atol=1e-9)  # deterministic physics
        np.testing.assert_allclose(o2["robot_obs"][0], o1["robot_obs"][0], atol=1e-9)
        np.testing.assert_allclose(o2["scene_obs"], np.repeat(o1["scene_obs"], 2, axis=0), atol=1e-9)
    finally:
        two.close()
        one.close()


def test_generate_writes_calvins_layout(tmp_path):
    cfg = CalvinGenerate(episodes=1, chain_len=2, tasks=["articulated"], batch=1, seed=3)
    summary = generate_split(tmp_path, cfg, progress=False)
    split = tmp_path / "training"
    assert summary["episodes"] == 1 and summary["annotations"] >= 1 and summary == check_split(split, every=1)
    start, end = np.load(split / "ep_start_end_ids.npy")[0]
    frame = np.load(split / f"episode_{start:07d}.npz")
    shapes = {k: frame[k].shape for k in frame.files}
    assert shapes == {"rgb_static": (200, 200, 3), "rgb_gripper": (84, 84, 3), "depth_static": (200, 200),
                      "depth_gripper": (84, 84), "actions": (7,), "rel_actions": (7,), "robot_obs": (15,),
                      "scene_obs": (24,)}  # fmt: skip
    assert frame["rgb_static"].std() > 10 and set(np.unique(frame["rel_actions"][6])) <= {-1.0, 1.0}
    ann = np.load(split / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
    (a0, a1), task = ann["info"]["indx"][0], ann["language"]["task"][0]
    assert start <= a0 < a1 <= end and task in S.ARTICULATED
    # the annotated subtask is done by CALVIN's checker between its first and last frame
    first, last = np.load(split / f"episode_{a0:07d}.npz"), np.load(split / f"episode_{a1:07d}.npz")
    oracle = CalvinOracle.from_calvin()
    env = make_calvin_env(None, 1, scene="D", cameras_on=False, processes=False, oracle=oracle)
    try:
        s0 = env.set_state({"robot_obs": first["robot_obs"][None], "scene_obs": first["scene_obs"][None]})
        st0 = env.get_state()
        env.set_state({"robot_obs": last["robot_obs"][None], "scene_obs": last["scene_obs"][None]})
        assert s0["scene_obs"].shape == (1, 24) and task in oracle.tasks_completed(st0, env.get_state())
    finally:
        env.close()
    info = np.load(split / "scene_info.npy", allow_pickle=True).item()
    assert info == {"calvin_scene_D": [int(start), int(end)]}  # CALVIN's scene_info.npy: scene → frame range
    # the split's env config, as in CALVIN's datasets: the evaluation can be built from the generated folder
    built = make_calvin_env(tmp_path, 1, split="training", cameras_on=False, processes=False, oracle=oracle)
    built.close()
