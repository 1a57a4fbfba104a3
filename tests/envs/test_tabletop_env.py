import gymnasium as gym
import numpy as np
import pytest

from vampo.envs import protocol
from vampo.envs.tabletop import SCENES, TabletopEnv, TabletopVecEnv, sample_start_state
from vampo.envs.tabletop import scene as S


def test_observation_keys_shapes_dtypes():
    env = TabletopEnv("A")
    obs, info = env.reset(seed=0)
    assert info["scene"] == "A"
    assert obs["rgb_static"].shape == (64, 64, 3) and obs["rgb_static"].dtype == np.uint8
    assert obs["rgb_gripper"].shape == (32, 32, 3) and obs["rgb_gripper"].dtype == np.uint8
    assert obs["robot_obs"].shape == (15,) and obs["robot_obs"].dtype == np.float32
    assert obs["scene_obs"].shape == (24,) and obs["scene_obs"].dtype == np.float32
    assert env.observation_space.contains(obs)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert set(obs) >= set(protocol.OBS_KEYS) and isinstance(info["completed_tasks"], set)


def test_vec_env_batches_and_calvin_sizes():
    env = TabletopVecEnv(4, ["A", "B", "C", "D"], image_size=200, gripper_size=84, depth=True)
    obs = env.reset(seed=1)
    assert obs["rgb_static"].shape == (4, 200, 200, 3)
    assert obs["rgb_gripper"].shape == (4, 84, 84, 3)
    assert obs["depth_static"].shape == (4, 200, 200) and obs["depth_static"].dtype == np.float32
    obs = env.step(np.zeros((4, 7), np.float32))
    assert obs["robot_obs"].shape == (4, 15)


def test_scenes_look_different():
    env = TabletopVecEnv(4, sorted(SCENES))
    state = sample_start_state("A", np.random.default_rng(0))
    obs = env.reset(states={k: np.repeat(v[None], 4, 0) for k, v in state.items()})
    imgs = obs["rgb_static"].astype(int)
    for i in range(4):
        for j in range(i + 1, 4):
            assert np.abs(imgs[i] - imgs[j]).mean() > 5


def test_seeded_reset_is_deterministic_and_state_round_trips():
    env = TabletopEnv("C")
    a, _ = env.reset(seed=3)
    b, _ = env.reset(seed=3)
    np.testing.assert_array_equal(a["rgb_static"], b["rgb_static"])
    for _ in range(5):
        env.step(np.array([0.5, -0.3, -1, 0, 0, 0.2, -1], np.float32))
    state = env.get_state()
    img = env.render()
    c, _ = env.reset(options={"state": state})
    np.testing.assert_array_equal(c["rgb_static"], img)
    np.testing.assert_allclose(c["robot_obs"], state["robot_obs"].astype(np.float32))


def test_calvin_action_scaling_and_clipping():
    env = TabletopVecEnv(1, "A", render=False)
    env.reset(seed=0)
    before = env.get_state()["robot_obs"][0]
    env.step(np.array([[0.5, -2.0, 0.0, 0.0, 0.0, 1.0, 1.0]], np.float32))
    after = env.get_state()["robot_obs"][0]
    np.testing.assert_allclose(after[:3] - before[:3], [0.5 / 50, -1.0 / 50, 0.0], atol=1e-9)  # clipped to -1
    np.testing.assert_allclose(S.wrap_angle(after[5] - before[5]), 1.0 / 20, atol=1e-9)
    assert after[S.GRIP_ACTION] == 1.0
    np.testing.assert_allclose(
        protocol.rel_action(np.array([0.01, 0, 0]), np.zeros(3), np.array(-0.3)), [0.5, 0, 0, 0, 0, 0, -1]
    )


def test_gym_checker_and_bad_options():
    from gymnasium.utils.env_checker import check_env

    check_env(TabletopEnv("B"), skip_render_check=True)
    with pytest.raises(ValueError, match="unknown reset option"):
        TabletopEnv("A").reset(options={"scenery": "A"})
    with pytest.raises(ValueError, match="unknown scene"):
        TabletopVecEnv(1, "E")
    assert isinstance(TabletopEnv(), gym.Env)


def test_gripper_grasps_and_carries_a_block():
    env = TabletopVecEnv(1, "A", render=False)
    st = sample_start_state("A", np.random.default_rng(0))
    b6 = st["scene_obs"][S.BLOCK0 :].reshape(3, 6)
    b6[0, :3] = (0.0, 0.0, S.BLOCK_HALF)
    b6[0, 5] = 0.0
    b6[1, :3], b6[2, :3] = (0.2, -0.1, S.BLOCK_HALF), (-0.2, -0.1, S.BLOCK_HALF)
    st["robot_obs"][:3] = (0.0, 0.0, S.BLOCK_HALF)
    st["robot_obs"][5] = 0.0
    env.reset(states={k: v[None] for k, v in st.items()})
    for _ in range(3):  # close on the block
        env.step(np.array([[0, 0, 0, 0, 0, 0, -1]], np.float32))
    assert abs(env.robot[0, S.WIDTH] - 2 * S.BLOCK_HALF) < 1e-9
    for _ in range(5):  # lift 10 cm
        env.step(np.array([[0, 0, 1, 0, 0, 0, -1]], np.float32))
    assert env.scene[0, S.BLOCK0 + 2] == pytest.approx(S.BLOCK_HALF + 0.1)
    for _ in range(6):  # release: it falls back onto the table
        env.step(np.array([[0, 0, 0, 0, 0, 0, 1]], np.float32))
    assert env.scene[0, S.BLOCK0 + 2] == pytest.approx(S.BLOCK_HALF)
