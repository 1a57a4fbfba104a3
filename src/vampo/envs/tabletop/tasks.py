"""The task oracle: which of the 33 tasks a transition completed, judged only from the start and end state.

Like CALVIN's `Tasks`, success depends only on (start_state, end_state); thresholds follow CALVIN: 60° of
rotation, 10 cm of pushing, 5 cm of lifting, a state change of the LED and the bulb, and CALVIN's
`move_door_rel` for the drawer and the sliding lid: moved the right way by CALVIN's share of the travel
(drawer 0.12 of 0.275 m, lid 0.15 of 0.35 m), wherever it started. A state is any
mapping with `robot_obs` (15,) and `scene_obs` (24,) (an observation dict works), or the batched form with a
leading env dim. `push_into_drawer` (CALVIN's 34th task) is absent.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from vampo.envs.tabletop import scene as S
from vampo.envs.tabletop.physics import held_blocks, resting_blocks
from vampo.envs.tabletop.scene import BLOCK_NAMES, LayoutBatch, blocks_view, wrap_angle

ROTATE_MIN = np.deg2rad(60.0)
PUSH_MIN = 0.10
LIFT_MIN = 0.05
# CALVIN's move_door_rel thresholds as shares of the joint's travel (new_playtable_tasks.yaml over the URDF limits)
DRAWER_MOVE = 0.12 / 0.275
SLIDER_MOVE = 0.15 / 0.35


def _block_tasks(kind: str, suffixes: Sequence[str]) -> list[str]:
    return [f"{kind}_{c}_block_{s}" for s in suffixes for c in BLOCK_NAMES]


TASK_CATEGORIES: dict[str, list[str]] = {
    "rotate": _block_tasks("rotate", ("right", "left")),
    "push": _block_tasks("push", ("right", "left")),
    "lift": _block_tasks("lift", ("table", "slider", "drawer")),
    "place": ["place_in_slider", "place_in_drawer"],
    "stack": ["stack_block", "unstack_block"],
    "drawer": ["open_drawer", "close_drawer"],
    "slider": ["move_slider_left", "move_slider_right"],
    "led": ["turn_on_led", "turn_off_led"],
    "lightbulb": ["turn_on_lightbulb", "turn_off_lightbulb"],
}
TASKS: tuple[str, ...] = tuple(t for ts in TASK_CATEGORIES.values() for t in ts)
TASK_INDEX = {t: i for i, t in enumerate(TASKS)}
CATEGORY_OF = {t: c for c, ts in TASK_CATEGORIES.items() for t in ts}
# Task suites a chain draws from (`env.suite`). "all": CALVIN's tasks. "fixtures": the articulated ones (drawer,
# sliding lid, button/LED, switch/bulb), whose parts are large enough at 64 px for a CPU-scale policy to see and
# which an MLP on the true state clones (docs/design.md §12, the demo suite).
SUITES: dict[str, tuple[str, ...]] = {
    "all": TASKS,
    "fixtures": tuple(t for c in ("drawer", "slider", "led", "lightbulb") for t in TASK_CATEGORIES[c]),
}


# Tasks of a fixture that the scene makes exclusive — while one is due the other is already done (the drawer is
# open or closed, the bulb lit or dark) — under CALVIN's names, which the CALVIN environment shares: what
# `train-agm goal_twin_mix` mixes the goal of a task with.
EXCLUSIVE_TWINS: dict[str, str] = {
    t: u for c in ("drawer", "slider", "led", "lightbulb") for t, u in [TASK_CATEGORIES[c], TASK_CATEGORIES[c][::-1]]
}


def suite_tasks(suite: str) -> tuple[str, ...]:
    """The tasks of a named suite (`SUITES`)."""
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; known suites: {sorted(SUITES)}")
    return SUITES[suite]


def task_id(task: str) -> int:
    if task not in TASK_INDEX:
        raise ValueError(f"unknown task {task!r}; known tasks: {list(TASKS)}")
    return TASK_INDEX[task]


def _batch(state: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, bool]:
    try:
        robot = np.asarray(state["robot_obs"], dtype=np.float64)
        scene = np.asarray(state["scene_obs"], dtype=np.float64)
    except KeyError as e:
        raise KeyError(f"a state needs 'robot_obs' and 'scene_obs'; missing {e}") from None
    single = robot.ndim == 1
    return np.atleast_2d(robot), np.atleast_2d(scene), single


def completion_matrix(
    start: Mapping[str, np.ndarray], end: Mapping[str, np.ndarray], layout: LayoutBatch
) -> np.ndarray:
    """(N, len(TASKS)) bool: task j completed between start[i] and end[i]."""
    r0, s0, _ = _batch(start)
    r1, s1, _ = _batch(end)
    n = r0.shape[0]
    b0, b1 = blocks_view(s0), blocks_view(s1)
    rest0, code0 = resting_blocks(r0, s0, layout)
    rest1, code1 = resting_blocks(r1, s1, layout)
    held0, held1 = held_blocks(r0, s0), held_blocks(r1, s1)
    table0 = rest0 & (code0 == S.SUPPORT_TABLE)
    table1 = rest1 & (code1 == S.SUPPORT_TABLE)
    slider0 = rest0 & ((code0 == S.SUPPORT_SLIDER_L) | (code0 == S.SUPPORT_SLIDER_R))
    slider1 = rest1 & ((code1 == S.SUPPORT_SLIDER_L) | (code1 == S.SUPPORT_SLIDER_R))
    drawer0 = rest0 & (code0 == S.SUPPORT_DRAWER)
    drawer1 = rest1 & (code1 == S.SUPPORT_DRAWER)
    stacked0 = rest0 & (code0 >= S.SUPPORT_BLOCK0)
    stacked1 = rest1 & (code1 >= S.SUPPORT_BLOCK0)
    d_yaw = wrap_angle(b1[..., 5] - b0[..., 5])
    dx = b1[..., 0] - b0[..., 0]
    lifted = held1 & (b1[..., 2] - b0[..., 2] > LIFT_MIN)
    done = {}
    for i, c in enumerate(BLOCK_NAMES):
        both = table0[:, i] & table1[:, i]
        done[f"rotate_{c}_block_right"] = both & (d_yaw[:, i] < -ROTATE_MIN)
        done[f"rotate_{c}_block_left"] = both & (d_yaw[:, i] > ROTATE_MIN)
        done[f"push_{c}_block_right"] = both & (dx[:, i] > PUSH_MIN)
        done[f"push_{c}_block_left"] = both & (dx[:, i] < -PUSH_MIN)
        done[f"lift_{c}_block_table"] = table0[:, i] & lifted[:, i]
        done[f"lift_{c}_block_slider"] = slider0[:, i] & lifted[:, i]
        done[f"lift_{c}_block_drawer"] = drawer0[:, i] & lifted[:, i]
    done["place_in_slider"] = (held0 & slider1).any(-1)
    done["place_in_drawer"] = (held0 & drawer1).any(-1)
    done["stack_block"] = (held0 & stacked1).any(-1)
    done["unstack_block"] = (stacked0 & table1).any(-1)
    # relative moves, as CALVIN's move_door_rel (the share of travel is CALVIN's, the start does not matter)
    d_drawer = (s1[:, S.DRAWER] - s0[:, S.DRAWER]) / S.DRAWER_MAX
    d_slider = (s1[:, S.SLIDER] - s0[:, S.SLIDER]) / S.SLIDER_MAX
    done["open_drawer"] = d_drawer > DRAWER_MOVE
    done["close_drawer"] = d_drawer < -DRAWER_MOVE
    done["move_slider_left"] = d_slider < -SLIDER_MOVE
    done["move_slider_right"] = d_slider > SLIDER_MOVE
    for key, idx in (("led", S.LED), ("lightbulb", S.LIGHTBULB)):
        on0, on1 = s0[:, idx] > 0.5, s1[:, idx] > 0.5
        done[f"turn_on_{key}"] = ~on0 & on1
        done[f"turn_off_{key}"] = on0 & ~on1
    return np.stack([np.broadcast_to(done[t], (n,)) for t in TASKS], -1)


class TaskOracle:
    """CALVIN-style oracle for one scene variant (or a batch of envs with their own variants)."""

    def __init__(self, scenes: str | Sequence[str] = "A"):
        self.layout = LayoutBatch([scenes] if isinstance(scenes, str) else scenes)

    def _layout(self, n: int) -> LayoutBatch:
        if len(self.layout) == n:
            return self.layout
        if len(self.layout) == 1:
            return LayoutBatch(self.layout.scenes * n)
        raise ValueError(f"oracle built for {len(self.layout)} envs, got a batch of {n}")

    def tasks_completed(self, start_state: Mapping[str, np.ndarray], end_state: Mapping[str, np.ndarray]) -> set[str]:
        """Names of the tasks completed between two single-env states."""
        r0, _, single = _batch(start_state)
        if not single and r0.shape[0] != 1:
            raise ValueError("tasks_completed takes single-env states; use success() or completion_matrix()")
        m = completion_matrix(start_state, end_state, self._layout(1))[0]
        return {t for t, ok in zip(TASKS, m, strict=True) if ok}

    def success(
        self, start: Mapping[str, np.ndarray], end: Mapping[str, np.ndarray], tasks: Sequence[str]
    ) -> np.ndarray:
        """Batched check (N,) bool: env i completed tasks[i] between start[i] and end[i]."""
        r0, _, _ = _batch(start)
        m = completion_matrix(start, end, self._layout(r0.shape[0]))
        ids = np.array([task_id(t) for t in tasks])
        return m[np.arange(m.shape[0]), ids]


def tasks_completed(
    start_state: Mapping[str, np.ndarray], end_state: Mapping[str, np.ndarray], scene: str = "A"
) -> set[str]:
    """The interface function of docs/interfaces.md for one env of scene variant `scene`."""
    return TaskOracle(scene).tasks_completed(start_state, end_state)
