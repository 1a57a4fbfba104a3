"""MetaWorld adapter: task tables, action mapping, observations, camera orientation, experts, seeding."""

import numpy as np
import pytest

from vampo.envs import protocol
from vampo.envs.metaworld import MT10, MT50, TASK_DESCRIPTIONS, from_metaworld, resolve_tasks, to_metaworld
from vampo.envs.metaworld.actions import POS_GAIN


def test_task_tables_match_the_installed_metaworld(mw):
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS, MT10_V3
    from metaworld.policies import ENV_POLICY_MAP

    assert MT10 == tuple(MT10_V3) and MT50 == tuple(ALL_V3_ENVIRONMENTS)
    assert set(ENV_POLICY_MAP) == set(MT50)
    assert all(TASK_DESCRIPTIONS[t].strip() for t in MT50) and len(set(TASK_DESCRIPTIONS.values())) == 50


def test_resolve_tasks():
    assert resolve_tasks("mt10") == list(MT10) and len(resolve_tasks("MT50")) == 50
    assert resolve_tasks("reach, push-v3,reach-v3") == ["reach-v3", "push-v3"]
    assert resolve_tasks(["mt10", "hammer-v3"])[-1] == "hammer-v3"
    with pytest.raises(ValueError, match="'fly-v3'"):
        resolve_tasks("reach-v3,fly-v3")


def test_action_mapping_round_trip_and_scale():
    rng = np.random.default_rng(0)
    mw_actions = rng.uniform(-1, 1, (100, 4)).astype(np.float32)
    np.testing.assert_allclose(to_metaworld(from_metaworld(mw_actions)), mw_actions, atol=1e-6)
    ours = rng.uniform(-1, 1, (100, 7)).astype(np.float32)
    ours[:, :3] /= POS_GAIN  # the positions MetaWorld can reach in one step
    back = from_metaworld(to_metaworld(ours))
    np.testing.assert_allclose(back[:, [0, 1, 2, 6]], ours[:, [0, 1, 2, 6]], atol=1e-6)
    assert np.all(back[:, 3:6] == 0)  # MetaWorld has no orientation control
    # Δpos = a / 50 m: 0.5 is MetaWorld's full 1 cm step; +1 (open) is effort −1, −1 (close) is effort +1
    np.testing.assert_allclose(to_metaworld([[0.5, -0.25, 1.0, 0.3, 0, 0, -1.0]]), [[1.0, -0.5, 1.0, 1.0]])
    assert to_metaworld(np.zeros(7) + [0, 0, 0, 0, 0, 0, 1.0])[3] == -1.0


def test_a_relative_action_moves_the_hand_target_by_delta_over_50(mw):
    from vampo.envs.metaworld.env import MetaWorldVecEnv

    env = MetaWorldVecEnv(["reach-v3"], images=False)
    env.reset(seeds=[3])
    data = env.slots[0].env.data
    before = data.mocap_pos[0].copy()
    env.step(np.array([[0.25, -0.1, 0.05, 0.7, 0.7, 0.7, 1.0]], np.float32))
    np.testing.assert_allclose(data.mocap_pos[0] - before, [0.25 / 50, -0.1 / 50, 0.05 / 50], atol=1e-9)
    env.close()


def test_observations_shapes_dtypes_and_mapping(gl):
    from vampo.envs.metaworld.env import MetaWorldVecEnv

    env = MetaWorldVecEnv(["reach-v3", "push-v3"], image_size=48, gripper_size=24, depth=True)
    obs = env.reset(seeds=[0, 1])
    assert set(obs) >= set(protocol.OBS_KEYS)
    assert obs["rgb_static"].shape == (2, 48, 48, 3) and obs["rgb_static"].dtype == np.uint8
    assert obs["rgb_gripper"].shape == (2, 24, 24, 3) and obs["rgb_gripper"].dtype == np.uint8
    assert obs["depth_static"].shape == (2, 48, 48) and obs["depth_static"].dtype == np.float32
    assert np.isfinite(obs["depth_gripper"]).all() and (obs["depth_static"] > 0).all()
    assert obs["robot_obs"].shape == (2, 15) and obs["robot_obs"].dtype == np.float32
    assert obs["scene_obs"].shape == (2, 24) and obs["scene_obs"].dtype == np.float32
    assert obs["rgb_static"].std() > 10  # a real picture, not a blank buffer
    for i, slot in enumerate(env.slots):
        raw = env.get_state()["metaworld_obs"][i]
        np.testing.assert_allclose(obs["robot_obs"][i, :3], slot.env.tcp_center, atol=1e-6)
        assert np.all(obs["robot_obs"][i, 3:6] == 0) and obs["robot_obs"][i, 14] == protocol.GRIPPER_OPEN
        np.testing.assert_allclose(obs["robot_obs"][i, 6], raw[3] * 0.1, atol=1e-6)
        np.testing.assert_allclose(obs["robot_obs"][i, 7:14], slot.env.data.qpos[:7], atol=1e-6)
        np.testing.assert_allclose(obs["scene_obs"][i, :14], raw[4:18], atol=1e-6)
        np.testing.assert_allclose(obs["scene_obs"][i, 14:17], slot.env._target_pos, atol=1e-6)
        assert np.all(obs["scene_obs"][i, 17:] == 0)
    obs = env.step(np.tile([[0, 0, 0, 0, 0, 0, -0.6]], (2, 1)).astype(np.float32), mask=np.array([False, True]))
    assert obs["robot_obs"][0, 14] == 1.0 and obs["robot_obs"][1, 14] == pytest.approx(-0.6)
    assert [s.env.curr_path_length for s in env.slots] == [0, 1]
    env.close()


def test_corner_camera_is_rotated_upright(gl):
    import mujoco

    from vampo.envs.metaworld.env import MetaWorldVecEnv

    env = MetaWorldVecEnv(["pick-place-v3"], image_size=64, images=False)
    env.reset(seeds=[0])
    ours = env.render()[0]
    slot = env.slots[0]
    assert slot.upright == {"corner": True, "gripperPOV": False}
    model, data = slot.env.model, slot.env.data
    raw_renderer = mujoco.Renderer(model, 64, 64)  # what MuJoCo gives for the camera as defined
    raw_renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    raw_renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    raw_renderer.update_scene(data, camera="corner")
    raw = raw_renderer.render()
    raw_renderer.close()
    assert np.abs(ours.astype(int) - raw[::-1, ::-1]).mean() < 1.0  # a 180° rotation of the raw render
    assert np.abs(ours.astype(int) - raw).mean() > 10 and np.abs(ours.astype(int) - raw[::-1]).mean() > 10
    # ... which is exactly what an upright camera at the same pose (rolled by 180°) renders
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "corner")
    q = model.cam_quat[cid].copy()
    rolled = np.zeros(4)
    mujoco.mju_mulQuat(rolled, q, np.array([0.0, 0.0, 0.0, 1.0]))  # 180° about the optical axis
    model.cam_quat[cid] = rolled
    mujoco.mj_forward(model, data)
    upright, _ = slot.renderer.render(data, "corner", 64, upright=False)
    model.cam_quat[cid] = q
    mujoco.mj_forward(model, data)
    assert np.abs(ours.astype(int) - upright).mean() < 1.0
    env.close()


def test_depth_matches_mujoco_renderer(gl):
    import mujoco

    from vampo.envs.metaworld.env import MetaWorldVecEnv

    env = MetaWorldVecEnv(["drawer-open-v3"], image_size=32, gripper_size=32, depth=True)
    obs = env.reset(seeds=[0])
    model, data = env.slots[0].env.model, env.slots[0].env.data
    r = mujoco.Renderer(model, 32, 32)
    r.enable_depth_rendering()
    r.update_scene(data, camera="gripperPOV")  # not rotated
    ref = r.render()
    r.close()
    near = ref < 5.0  # the scene, not the far background
    np.testing.assert_allclose(obs["depth_gripper"][0][near], ref[near], rtol=1e-3, atol=1e-3)
    env.close()


def test_experts_succeed_and_episodes_are_seeded(mw):
    from vampo.envs.metaworld.env import MetaWorldVecEnv
    from vampo.envs.metaworld.rollout import ExpertController, episode_seed, run_episodes

    tasks = ["reach-v3", "drawer-close-v3", "button-press-topdown-v3"]
    env = MetaWorldVecEnv(tasks + ["reach-v3"], images=False)
    seeds = [episode_seed(0, t, 0) for t in tasks]
    eps = run_episodes(env, ExpertController(4), tasks, seeds, max_steps=300)
    assert [e.success for e in eps] == [True, True, True] and all(0 < e.steps < 300 for e in eps)
    # the same seeds give the same layouts and episodes, in any slot order; other seeds move the goal
    again = run_episodes(env, ExpertController(4), tasks[::-1], seeds[::-1], max_steps=300)
    assert [e.steps for e in again[::-1]] == [e.steps for e in eps]
    goal = lambda s: env.reset(seeds=[s], tasks=["reach-v3"], indices=[3])["scene_obs"][3, 14:17].copy()
    np.testing.assert_array_equal(goal(seeds[0]), goal(seeds[0]))
    assert np.abs(goal(seeds[0]) - goal(seeds[0] + 1)).max() > 1e-3
    env.close()


def test_recorded_rel_actions_replay_to_the_same_success(gl):
    from vampo.envs.metaworld.env import MetaWorldVecEnv
    from vampo.envs.metaworld.rollout import ExpertController, run_episodes

    env = MetaWorldVecEnv(["push-v3"], image_size=32, gripper_size=16)
    (ep,) = run_episodes(env, ExpertController(1, noise=0.1, seed=1), ["push-v3"], [7], max_steps=300, record=True)
    assert ep.success and ep.frames["rgb_static"].shape == (ep.steps + 1, 32, 32, 3)
    assert ep.rel_actions.shape == (ep.steps + 1, 7) and np.abs(ep.rel_actions).max() <= 1.0
    np.testing.assert_allclose(ep.actions[:, :3], ep.frames["robot_obs"][:, :3] + ep.rel_actions[:, :3] / 50)
    obs = env.reset(seeds=[7])
    np.testing.assert_array_equal(obs["rgb_static"][0], ep.frames["rgb_static"][0])
    for t in range(ep.steps):
        assert not env.success[0]
        obs = env.step(ep.rel_actions[t : t + 1].astype(np.float32))
    assert env.success[0]
    np.testing.assert_allclose(obs["robot_obs"][0], ep.frames["robot_obs"][-1], atol=1e-6)
    env.close()
