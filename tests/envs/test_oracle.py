import numpy as np
import pytest

from vampo.envs.tabletop import TASK_CATEGORIES, TASKS, TaskOracle, sample_start_state, tasks_completed
from vampo.envs.tabletop import scene as S
from vampo.envs.tabletop.chains import with_held_block
from vampo.envs.tabletop.physics import step
from vampo.envs.tabletop.scene import LayoutBatch
from vampo.envs.tabletop.tasks import completion_matrix


def _start(seed=0, scene="A"):
    st = sample_start_state(scene, np.random.default_rng(seed))
    b6 = st["scene_obs"][S.BLOCK0 :].reshape(3, 6)
    b6[:, :3] = [(-0.15, -0.05, S.BLOCK_HALF), (0.0, 0.08, S.BLOCK_HALF), (0.15, -0.12, S.BLOCK_HALF)]
    return st


def test_task_set_size():
    assert len(TASKS) >= 16 and len(set(TASKS)) == len(TASKS)
    assert len(TASK_CATEGORIES) >= 6


def test_no_change_no_task():
    st = _start()
    assert tasks_completed(st, st) == set()


@pytest.mark.parametrize(
    "edit, task",
    [
        (lambda s: s["scene_obs"].__setitem__(S.BLOCK0 + 0, -0.15 + 0.12), "push_red_block_right"),
        (lambda s: s["scene_obs"].__setitem__(S.BLOCK0 + 6, 0.0 - 0.11), "push_blue_block_left"),
        (
            lambda s: s["scene_obs"].__setitem__(S.BLOCK0 + 17, S.wrap_angle(s["scene_obs"][S.BLOCK0 + 17] + 1.2)),
            "rotate_pink_block_left",
        ),
        (
            lambda s: s["scene_obs"].__setitem__(S.BLOCK0 + 5, S.wrap_angle(s["scene_obs"][S.BLOCK0 + 5] - 1.2)),
            "rotate_red_block_right",
        ),
    ],
)
def test_block_tasks_from_state_edits(edit, task):
    st = _start()
    end = {k: v.copy() for k, v in st.items()}
    edit(end)
    assert tasks_completed(st, end) == {task}


def test_fixture_tasks_from_state_edits():
    st = _start()
    st["scene_obs"][[S.DRAWER, S.SLIDER, S.LED, S.LIGHTBULB, S.SWITCH]] = (0.0, 0.0, 0.0, 0.0, 0.0)
    end = {k: v.copy() for k, v in st.items()}
    end["scene_obs"][[S.DRAWER, S.SLIDER, S.LED, S.LIGHTBULB, S.SWITCH]] = (
        S.DRAWER_MAX,
        S.SLIDER_MAX,
        1.0,
        1.0,
        S.SWITCH_MAX,
    )
    assert tasks_completed(st, end) == {"open_drawer", "move_slider_right", "turn_on_led", "turn_on_lightbulb"}
    assert tasks_completed(end, st) == {"close_drawer", "move_slider_left", "turn_off_led", "turn_off_lightbulb"}
    # CALVIN's move_door_rel: a relative move past its share of the travel (0.12 of 0.275 m for the drawer)
    part = {k: v.copy() for k, v in st.items()}
    part["scene_obs"][S.DRAWER] = 0.40 * S.DRAWER_MAX
    assert "open_drawer" not in tasks_completed(st, part)
    part["scene_obs"][S.DRAWER] = 0.45 * S.DRAWER_MAX
    assert "open_drawer" in tasks_completed(st, part)
    mid, more = ({k: v.copy() for k, v in st.items()} for _ in range(2))  # from mid-travel: still relative
    mid["scene_obs"][S.SLIDER], more["scene_obs"][S.SLIDER] = 0.5 * S.SLIDER_MAX, 0.95 * S.SLIDER_MAX
    assert "move_slider_right" in tasks_completed(mid, more)
    more["scene_obs"][S.SLIDER] = 0.9 * S.SLIDER_MAX
    assert "move_slider_right" not in tasks_completed(mid, more)


def test_lift_needs_a_held_block():
    st = _start()
    lifted = with_held_block(st, 0, height=0.1)
    assert tasks_completed(st, lifted) == {"lift_red_block_table"}
    dropped = {k: v.copy() for k, v in lifted.items()}
    dropped["robot_obs"][S.GRIP_ACTION] = 1.0  # not holding: a block in the air is not lifted
    assert tasks_completed(st, dropped) == set()


def test_batched_success_matches_single():
    st = _start()
    end = {k: v.copy() for k, v in st.items()}
    end["scene_obs"][S.LED] = 1 - end["scene_obs"][S.LED]
    task = "turn_on_led" if st["scene_obs"][S.LED] < 0.5 else "turn_off_led"
    batch = {k: np.stack([st[k], end[k]]) for k in st}
    ends = {k: np.stack([end[k], end[k]]) for k in st}
    ok = TaskOracle("A").success(batch, ends, [task, task])
    assert ok.tolist() == [True, False]


@pytest.mark.parametrize("scene", sorted(S.SCENES))
def test_random_actions_never_complete_a_task(scene):
    rng = np.random.default_rng(123)
    n = 200
    states = [sample_start_state(scene, rng) for _ in range(n)]
    robot = np.stack([s["robot_obs"] for s in states])
    sc = np.stack([s["scene_obs"] for s in states])
    start = {"robot_obs": robot.copy(), "scene_obs": sc.copy()}
    lay = LayoutBatch([scene] * n)
    ever = np.zeros((n, len(TASKS)), bool)
    for _ in range(360):
        robot, sc = step(robot, sc, rng.uniform(-1, 1, (n, 7)), lay)
        ever |= completion_matrix(start, {"robot_obs": robot, "scene_obs": sc}, lay)
    assert not ever.any(), {TASKS[j]: int(c) for j, c in enumerate(ever.sum(0)) if c}
