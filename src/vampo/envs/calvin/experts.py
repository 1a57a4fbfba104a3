"""Scripted experts inside CALVIN's simulator, acting through the same relative actions as a policy.

Each task is a short plan of way-points for the gripper (position, gripper open/closed), laid out from the live
simulator state: the table's link poses from PyBullet (drawer, sliding door, button, switch), the block poses
(`scene_obs`) and the robot's IK target. `geometry` finds, once per scene, where the handles are relative to their
links by casting rays at the table (`sim.LocalSim.geometry`). The controller drives calvin_env's IK target (which
integrates every relative action) towards the way-point — action = clip(50 · (way-point − target)) for position,
orientation held — and moves on when the gripper is there, the phase's own end test holds, or its step budget is
spent. Success is never judged here: CALVIN's task checker does it (`CalvinOracle`).

Tasks (all 34 of CALVIN's, `SUPPORTED`): open/close the drawer (a hook behind its handle bar, then pull; a push
on the bar), move the sliding door left/right (grasp its handle bar, slide, let go), turn the LED on/off (press the
button), turn the lightbulb on/off (push the switch up its rail, or press its top down it with the tool pitched),
lift a block from the table, the cabinet's open compartment (sliding the door off it first, when a previous move
left it half across: CALVIN counts a door move at 0.15 of 0.28) or the drawer, push / rotate a block on the table,
push the table's block over the edge into the open drawer, place a held block in the cabinet (the compartment the
door leaves open, beside a block already there) or the drawer, stack it on another block, unstack the top block.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vampo.envs import protocol

SAFE_Z = 0.60  # travel height of the tool centre point (the table top is at ~0.46, the blocks are 4 cm tall)
CABINET_Z = 0.76  # travel height of a held block over the sliding cabinet and its door
DOOR_MARGIN = 0.045  # how near the sliding door's edge a block may be grasped or set down
TIP = 0.02  # the tool centre point sits this far above the lowest point of the fingers
OPEN, CLOSE = protocol.GRIPPER_OPEN, protocol.GRIPPER_CLOSE
BLOCK_TASKS = tuple(f"{verb}_{c}_block_{d}" for verb in ("lift", "push", "rotate") for c in ("red", "blue", "pink")
                    for d in (("table",) if verb == "lift" else ("left", "right")))  # fmt: skip
ARTICULATED = ("open_drawer", "close_drawer", "move_slider_left", "move_slider_right", "turn_on_led", "turn_off_led",
               "turn_on_lightbulb", "turn_off_lightbulb")  # fmt: skip
LIFT_ELSEWHERE = tuple(f"lift_{c}_block_{w}" for c in ("red", "blue", "pink") for w in ("slider", "drawer"))
SUPPORTED = ARTICULATED + BLOCK_TASKS + LIFT_ELSEWHERE + ("place_in_slider", "place_in_drawer", "stack_block",
                                                          "unstack_block", "push_into_drawer")  # fmt: skip
EVAL_ORIENTATION = np.array([3.09045411, -0.02908596, 1.50013585])  # tcp euler of CALVIN's evaluation start pose
BLOCK_SLOT = {"red_block": 6, "blue_block": 12, "pink_block": 18}  # scene_obs offsets of each block's pose in D


@dataclass
class Phase:
    """Go to `goal(state)` with the gripper at `grip`; done at the goal (`tol`), when `until(state)`, or after
    `steps`. `speed` caps the action (1 = 2 cm per step)."""

    goal: Callable[[Mapping[str, Any]], np.ndarray]
    grip: float
    steps: int = 60
    tol: float = 0.01
    speed: float = 1.0
    until: Callable[[Mapping[str, Any]], bool] | None = None
    yaw: Callable[[Mapping[str, Any]], float] | None = None  # a tool yaw to turn to (rad), else the plan's
    tilt: np.ndarray | None = None  # added to the tool's euler angles (e.g. a pitch to reach further)


def _links(state: Mapping[str, Any]) -> Mapping[str, Any]:
    return state["sim"]["links"]


def _link(state: Mapping[str, Any], name: str) -> np.ndarray:
    return np.asarray(_links(state)[name]["pos"], dtype=np.float64)


def _fixed(p: Sequence[float]) -> Callable[[Mapping[str, Any]], np.ndarray]:
    arr = np.asarray(p, dtype=np.float64)
    return lambda state: arr


def _up_from(state: Mapping[str, Any], z: float = SAFE_Z) -> Phase:
    """Rise straight up to the travel height `z` (from wherever the last task left the gripper)."""
    tcp = np.asarray(state["robot_obs"][:3], dtype=np.float64)
    return Phase(_fixed([tcp[0], tcp[1], max(z, tcp[2])]), OPEN if state["robot_obs"][14] > 0 else CLOSE,
                 steps=40, tol=0.02)  # fmt: skip


def _rise(z: float) -> Phase:
    """Straight up from wherever the gripper is when the phase starts, to height `z`."""
    def goal(s: Mapping[str, Any]) -> np.ndarray:
        tcp = np.asarray(s["robot_obs"][:3], dtype=np.float64)
        return np.array([tcp[0], tcp[1], max(z, tcp[2])])

    return Phase(goal, CLOSE, steps=40, tol=0.02)


def _door_span(state: Mapping[str, Any]) -> tuple[float, float]:
    """The sliding door's extent along x now."""
    lo, hi = _links(state)["slide_link"]["aabb"]
    return float(lo[0]), float(hi[0])


def _clear_door(state: Mapping[str, Any], g: Mapping[str, Any], x: float) -> list[Phase]:
    """Slide the door all the way off x first when it covers x: CALVIN's checker counts a door move at 0.15 of its
    0.28 travel, so a chain's next subtask may find the door half across the compartment it needs."""
    lo, hi = _door_span(state)
    if not lo - DOOR_MARGIN < x < hi + DOOR_MARGIN:
        return []
    away = "move_slider_right" if x < (lo + hi) / 2 else "move_slider_left"  # the joint grows towards −x ("left")
    return plan(away, state, g)


def _above(p: np.ndarray, grip: float) -> Phase:
    return Phase(_fixed([p[0], p[1], SAFE_Z]), grip, steps=60, tol=0.015)


def _block_pose(state: Mapping[str, Any], block: str) -> tuple[np.ndarray, float]:
    # scene_obs lists the blocks in the order of the scene's config (A and C differ from D): the simulator says
    s = state["sim"]["slots"][block] if "slots" in state.get("sim", {}) else BLOCK_SLOT[block]
    scene = np.asarray(state["scene_obs"], dtype=np.float64)
    return scene[s : s + 3].copy(), float(scene[s + 5])


def _grasp_yaw(block_yaw: float, tool_yaw: float) -> float:
    """The tool yaw that puts the fingers across the block's narrow side, nearest to the current yaw."""
    # the fingers close along the tool's x axis; at the start pose (yaw ≈ π/2) they pinch a block whose yaw is π/2
    base = block_yaw
    k = np.round((tool_yaw - base) / np.pi)
    return float(base + k * np.pi)


def plan(task: str, state: Mapping[str, Any], geometry: Mapping[str, Any]) -> list[Phase]:
    """The phases of `task` from single-env `state` (robot_obs, scene_obs, sim); [] when there is no expert."""
    g = geometry
    first = [_up_from(state)]
    if task == "open_drawer":
        hook = _link(state, "drawer_link") + g["drawer_hook"]
        pull = g["drawer_pull"]
        return first + [
            _above(hook, CLOSE),
            Phase(lambda s: _link(s, "drawer_link") + g["drawer_hook"] * [1, 1, 0] + [0, 0, g["drawer_hook"][2]],
                  CLOSE, steps=40, speed=0.5),
            Phase(lambda s: _link(s, "drawer_link") + g["drawer_hook"] + [0, -pull, 0], CLOSE, steps=80, speed=0.5,
                  until=lambda s: s["scene_obs"][1] > 0.2),
        ]  # fmt: skip
    if task == "close_drawer":
        front = _link(state, "drawer_link") + g["drawer_front"] + [0, -0.03, 0]
        return first + [
            _above(front, CLOSE),
            Phase(_fixed(front), CLOSE, steps=40, speed=0.5),
            Phase(lambda s: _link(s, "drawer_link") + g["drawer_front"] + [0, 0.02 + s["scene_obs"][1], 0], CLOSE,
                  steps=80, speed=0.5, until=lambda s: s["scene_obs"][1] < 0.01),
            Phase(lambda s: _link(s, "drawer_link") + g["drawer_front"] + [0, -0.06, 0], CLOSE, steps=20),
        ]  # fmt: skip
    if task in ("move_slider_left", "move_slider_right"):
        handle = _link(state, "slide_link") + g["slide_handle"]
        left = task.endswith("left")
        # the door's joint grows towards world −x ("left"); travel 0.28, CALVIN needs 0.15 of it
        goal_state = 0.27 if left else 0.01
        sign = -1.0 if left else 1.0
        return first + [
            _above(handle, OPEN),
            Phase(lambda s: _link(s, "slide_link") + g["slide_handle"], OPEN, steps=50, speed=0.5),
            Phase(lambda s: _link(s, "slide_link") + g["slide_handle"], CLOSE, steps=8, tol=0.0),
            Phase(lambda s: _link(s, "slide_link") + g["slide_handle"]
                  + [sign * abs(goal_state - s["scene_obs"][0]) + sign * 0.01, 0, 0], CLOSE, steps=90, speed=0.5,
                  until=lambda s: abs(s["scene_obs"][0] - goal_state) < 0.015),
            Phase(lambda s: np.asarray(s["robot_obs"][:3], np.float64), OPEN, steps=8, tol=0.0),
            Phase(lambda s: np.asarray(s["robot_obs"][:3], np.float64) + [0, -0.08, 0], OPEN, steps=20),
        ]  # fmt: skip
    if task in ("turn_on_led", "turn_off_led"):
        top = _link(state, "button_link") + [0, 0, g["button_top"]]
        return first + [
            _above(top, CLOSE),
            Phase(_fixed(top + [0, 0, TIP + 0.02]), CLOSE, steps=40, speed=0.6),
            Phase(_fixed(top + [0, 0, TIP - 0.03]), CLOSE, steps=25, speed=0.3, tol=0.0,
                  until=lambda s: s["scene_obs"][2] > 0.015),  # the LED toggles past half the button's travel
            Phase(_fixed(top + [0, 0, TIP + 0.06]), CLOSE, steps=30),
        ]  # fmt: skip
    if task in ("turn_on_lightbulb", "turn_off_lightbulb"):
        axis = np.asarray(g["switch_axis"], dtype=np.float64)
        if task == "turn_on_lightbulb":  # push the lever's front face horizontally: it slides up its rail
            w = _link(state, "switch_link")
            start = np.array([w[0], w[1] + g["switch_front"][1] - 0.02, w[2] + 0.008])
            # next to the robot's base (x < 0: scenes B, C) a straight tool stalls against the lever; pitched, it
            # pushes it up
            tilt = np.array([0.0, 0.3, 0.0]) if w[0] < 0.0 else None
            return first + [
                _above(start, CLOSE),
                Phase(_fixed(start), CLOSE, steps=40, speed=0.6, tilt=tilt),
                Phase(_fixed(start + [0, 0.14, 0]), CLOSE, steps=60, speed=0.3, tilt=tilt,
                      until=lambda s: s["scene_obs"][3] > 0.065),
                Phase(lambda s: np.asarray(s["robot_obs"][:3], np.float64) + [0, -0.06, 0], CLOSE, steps=20),
            ]  # fmt: skip
        # press the lever's top down its rail, the tool pitched so that the arm reaches over the rail (straight
        # down, the lever's top is out of reach); the push follows the lever so that the fingers stay on it
        def top(s: Mapping[str, Any]) -> np.ndarray:
            return _link(s, "switch_link") + g["switch_top"] + [0, 0, TIP]

        start = top(state)
        tilt = np.array([0.0, -0.5, 0.0])
        return first + [
            Phase(_fixed([start[0], start[1] - 0.1, SAFE_Z + 0.08]), CLOSE, steps=60, tol=0.02, tilt=tilt),
            Phase(_fixed(start + [0, -0.04, 0.04]), CLOSE, steps=40, speed=0.6, tilt=tilt),
            Phase(_fixed(start), CLOSE, steps=30, speed=0.4, tol=0.006, tilt=tilt),
            Phase(lambda s: top(s) + [0, 0.0, -0.01] - 0.03 * axis, CLOSE, steps=100, speed=0.2, tol=0.0, tilt=tilt,
                  until=lambda s: s["scene_obs"][3] < 0.04),  # the light goes off below half the travel (0.055)
            Phase(lambda s: np.asarray(s["robot_obs"][:3], np.float64) + [0, -0.08, 0.02], CLOSE, steps=20),
        ]  # fmt: skip
    return _block_plan(task, state, g)


def _block_plan(task: str, state: Mapping[str, Any], g: Mapping[str, Any]) -> list[Phase]:
    first = [_up_from(state)]
    parts = task.split("_")
    if task.startswith(("lift_", "push_", "rotate_")) and task.endswith(("_table", "_left", "_right")) \
            and task != "push_into_drawer":  # fmt: skip
        block = f"{parts[1]}_block"
        pos, yaw = _block_pose(state, block)
        tool_yaw = float(state["sim"]["target_orn"][2])
        if task.startswith("lift_"):
            return first + _lift(block, pos, _grasp_yaw(yaw, tool_yaw), SAFE_Z)
        if task.startswith("push_"):
            sign = 1.0 if task.endswith("right") else -1.0  # CALVIN's "right" is world +x
            behind = pos + [-sign * 0.07, 0, 0.0]
            return first + [
                Phase(_fixed([behind[0], behind[1], SAFE_Z]), CLOSE, steps=60, tol=0.015),
                Phase(_fixed([behind[0], behind[1], pos[2] + 0.005]), CLOSE, steps=50, speed=0.5, tol=0.006),
                Phase(_fixed([pos[0] + sign * 0.1, pos[1], pos[2] + 0.005]), CLOSE, steps=60, speed=0.4),
            ]  # fmt: skip
        # rotate: grasp, turn the tool about z by ±70°, let go (CALVIN's "left" is counter-clockwise)
        grasp_yaw = _grasp_yaw(yaw, tool_yaw)
        turn = np.deg2rad(70.0) * (1.0 if task.endswith("left") else -1.0)
        return first + [
            Phase(_fixed([pos[0], pos[1], SAFE_Z]), OPEN, steps=60, tol=0.015, yaw=lambda s: grasp_yaw),
            Phase(lambda s: _block_pose(s, block)[0] + [0, 0, 0.005], OPEN, steps=50, speed=0.5, tol=0.006,
                  yaw=lambda s: grasp_yaw),
            Phase(lambda s: np.asarray(s["sim"]["target_pos"], np.float64), CLOSE, steps=10, tol=0.0,
                  yaw=lambda s: grasp_yaw),
            Phase(_fixed([pos[0], pos[1], pos[2] + 0.02]), CLOSE, steps=15, speed=0.5, yaw=lambda s: grasp_yaw),
            Phase(_fixed([pos[0], pos[1], pos[2] + 0.02]), CLOSE, steps=40, tol=0.0, yaw=lambda s: grasp_yaw + turn),
            Phase(_fixed([pos[0], pos[1], pos[2] + 0.005]), CLOSE, steps=10, tol=0.004, yaw=lambda s: grasp_yaw + turn),
            Phase(_fixed([pos[0], pos[1], pos[2] + 0.005]), OPEN, steps=10, tol=0.0, yaw=lambda s: grasp_yaw + turn),
            Phase(_fixed([pos[0], pos[1], SAFE_Z]), OPEN, steps=30, yaw=lambda s: grasp_yaw + turn),
        ]  # fmt: skip
    if task.startswith("lift_") and task.endswith(("_slider", "_drawer")):
        # from the cabinet's open compartment (over the door's height) or from the open drawer: a grasp from above
        block = f"{parts[1]}_block"
        pos, yaw = _block_pose(state, block)
        travel = CABINET_Z if task.endswith("_slider") else SAFE_Z
        first = [_up_from(state, travel)]  # over the door's height before moving towards the cabinet
        if task.endswith("_slider"):
            clear = _clear_door(state, g, float(pos[0]))
            first = clear + [_rise(travel)] if clear else first
        grasp_yaw = _grasp_yaw(yaw, float(state["sim"]["target_orn"][2]))
        if task.endswith("_slider"):  # the hand is long: turned much, it hits the compartment's walls; closing
            # the fingers on a block turned a little against them turns the block instead
            grasp_yaw = float(np.clip(grasp_yaw, EVAL_ORIENTATION[2] - 0.15, EVAL_ORIENTATION[2] + 0.15))
        # in the cabinet the hand grasps a little in front of the block's centre: at the back it touches the wall,
        # and CALVIN's place_in_slider then never starts (the robot must touch the held block only)
        return first + _lift(block, pos, grasp_yaw, travel, dy=-0.012 if task.endswith("_slider") else 0.0)
    if task == "unstack_block":  # lift the top block of the stack off the one below
        top = max(BLOCK_SLOT, key=lambda b: _block_pose(state, b)[0][2])
        pos, yaw = _block_pose(state, top)
        return first + _lift(top, pos, _grasp_yaw(yaw, float(state["sim"]["target_orn"][2])), SAFE_Z)
    if task == "push_into_drawer":  # the block on the table, pushed towards the robot over the edge into the drawer
        on_table = [b for b in BLOCK_SLOT if _on_table(state, b, g)]
        if not on_table:
            return []
        pos, _ = _block_pose(state, on_table[0])
        edge = float(g["surfaces"]["table"][0][1])  # the table's front edge (y)
        return first + [
            Phase(_fixed([pos[0], pos[1] + 0.07, SAFE_Z]), CLOSE, steps=60, tol=0.015),
            Phase(_fixed([pos[0], pos[1] + 0.07, pos[2] + 0.01]), CLOSE, steps=50, speed=0.5, tol=0.006),
            Phase(_fixed([pos[0], edge - 0.06, pos[2] + 0.01]), CLOSE, steps=80, speed=0.4),
            Phase(lambda s: np.asarray(s["robot_obs"][:3], np.float64) + [0, 0.02, 0.12], CLOSE, steps=30),
        ]  # fmt: skip
    if task in ("place_in_slider", "place_in_drawer", "stack_block"):
        held = _held_block(state)
        if held is None:
            return []
        if task == "place_in_drawer":
            spot = _link(state, "drawer_link") + g["drawer_inside"]
        elif task == "place_in_slider":
            spot = cabinet_spot(state, g, held)
        else:
            others = [b for b in BLOCK_SLOT if b != held and _block_pose(state, b)[0][2] < 0.48
                      and -0.2 < _block_pose(state, b)[0][1] < 0.0]  # fmt: skip
            if not others:
                return []
            spot = _block_pose(state, others[0])[0] + [0, 0, 0.045]
        # the sliding door is as tall as the cabinet (top at z ≈ 0.69): a held block passes over it, never through
        travel = CABINET_Z if task == "place_in_slider" else SAFE_Z
        hold_z = max(travel, float(state["robot_obs"][2]))
        return [
            Phase(_fixed([state["robot_obs"][0], state["robot_obs"][1], hold_z]), CLOSE, steps=30, tol=0.02),
            Phase(_fixed([spot[0], spot[1], hold_z]), CLOSE, steps=80, tol=0.015, speed=0.6),
            Phase(_fixed(spot + [0, 0, 0.03]), CLOSE, steps=60, speed=0.4, tol=0.008),
            Phase(_fixed(spot + [0, 0, 0.03]), OPEN, steps=10, tol=0.0),
            Phase(_fixed([spot[0], spot[1] - 0.05, hold_z]), OPEN, steps=40),
        ]
    return []


def _lift(block: str, pos: np.ndarray, grasp_yaw: float, travel: float, dy: float = 0.0) -> list[Phase]:
    """Above the block at `travel` height, down to it with the fingers open and across it, close, lift 12 cm;
    `dy` shifts the grasp along y (off the cabinet's back wall)."""
    def yaw(s: Mapping[str, Any]) -> float:
        return grasp_yaw

    off = np.array([0.0, dy, 0.0])
    return [
        Phase(_fixed([pos[0], pos[1] + dy, travel]), OPEN, steps=60, tol=0.015, yaw=yaw),
        Phase(lambda s: _block_pose(s, block)[0] + off, OPEN, steps=60, speed=0.5, tol=0.006, yaw=yaw),
        Phase(lambda s: np.asarray(s["sim"]["target_pos"], np.float64), CLOSE, steps=10, tol=0.0, yaw=yaw),
        Phase(_fixed([pos[0], pos[1], pos[2] + 0.12]), CLOSE, steps=40, speed=0.5, yaw=yaw),
    ]


def _on_table(state: Mapping[str, Any], block: str, g: Mapping[str, Any]) -> bool:
    """Whether the block stands on the table's surface (within its x/y range, at its height)."""
    (x0, y0, z0), (x1, y1, _) = np.asarray(g["surfaces"]["table"], dtype=np.float64)
    p = _block_pose(state, block)[0]
    return x0 - 0.03 <= p[0] <= x1 + 0.03 and y0 - 0.03 <= p[1] <= y1 + 0.03 and p[2] < z0 + 0.04


def cabinet_spot(state: Mapping[str, Any], g: Mapping[str, Any], held: str) -> np.ndarray:
    """Where a held block is set down in the sliding cabinet: in a compartment, clear of the door (wherever the last
    subtask left it) and of any block already standing there (CALVIN's chains may place a block beside another)."""
    d_lo, d_hi = _door_span(state)
    door_x = (d_lo + d_hi) / 2
    best, best_score = None, -np.inf
    for name in ("slider_left", "slider_right"):
        lo, hi = np.asarray(g["surfaces"][name], dtype=np.float64)
        others = [p for p in (_block_pose(state, b)[0] for b in BLOCK_SLOT if b != held)
                  if lo[0] - 0.03 <= p[0] <= hi[0] + 0.03 and lo[1] - 0.03 <= p[1] <= hi[1] + 0.03]  # fmt: skip
        centre = (lo + hi) / 2
        for x in np.linspace(lo[0] + 0.025, hi[0] - 0.025, 15):
            # clearance from the door and the other blocks (enough at 8 cm), then nearness to the centre
            door = max(d_lo - DOOR_MARGIN - x, x - d_hi - DOOR_MARGIN)
            clear = min([abs(x - o[0]) for o in others] + [0.08])
            score = min(door, 0.0) * 10 + clear - 0.01 * abs(x - centre[0]) + 0.001 * abs(centre[0] - door_x)
            if score > best_score:
                best, best_score = np.array([x, centre[1], lo[2] + 0.01]), score
    return best


CALVIN_BLOCK_NAMES = {"block_red": "red_block", "block_blue": "blue_block", "block_pink": "pink_block"}


def _held_block(state: Mapping[str, Any]) -> str | None:
    """The block ("red_block", …) that only the gripper touches (from CALVIN's contact lists), if any."""
    info = state["info"]
    robot = info["robot_info"]["uid"]
    for name, obj in info["scene_info"]["movable_objects"].items():
        touching = {c[2] for c in obj["contacts"]}
        if robot in touching and len(touching) == 1:
            return CALVIN_BLOCK_NAMES.get(name, name)
    return None


@dataclass
class _EnvPlan:
    task: str | None = None
    phases: list[Phase] = field(default_factory=list)
    k: int = 0  # current phase
    steps: int = 0  # steps in the current phase
    orn: np.ndarray | None = None  # the tool orientation every phase starts from
    retries: int = 0  # how often the plan was started over


class CalvinExpertController:
    """Scripted experts for N CALVIN envs (the `Controller` protocol: `begin`, `act` → (N, 1, 7) actions).

    `geometry[i]` is env i's handle geometry (`sim.LocalSim.geometry`, the same for every env of one scene);
    `noise` adds Gaussian action noise (position/orientation, in action units) so recorded demonstrations vary.
    """

    def __init__(self, geometry: Sequence[Mapping[str, Any]], noise: float = 0.0, seed: int = 0, retries: int = 1):
        self.geometry = list(geometry)
        self.n = len(self.geometry)
        self.noise = noise
        self.rng = np.random.default_rng(seed)
        self.retries = retries
        self.plans = [_EnvPlan() for _ in range(self.n)]

    def begin(self, state: Mapping[str, Any], tasks: Sequence[str | None], mask: np.ndarray) -> None:
        for i in np.flatnonzero(mask):
            self._start(i, tasks[i], _row(state, i))

    def _start(self, i: int, task: str | None, st: Mapping[str, Any], retries: int = 0) -> None:
        phases = plan(task, st, self.geometry[i]) if task is not None else []
        # every task starts from CALVIN's start orientation of the tool (a tilted or turned tool is set straight)
        orn = EVAL_ORIENTATION.copy()
        self.plans[i] = _EnvPlan(task, phases, orn=orn, retries=retries)

    def act(self, obs: Mapping[str, Any], state: Mapping[str, Any], mask: np.ndarray) -> np.ndarray:
        out = np.zeros((self.n, 1, protocol.ACTION_DIM), np.float32)
        for i in np.flatnonzero(mask):
            out[i, 0] = self._act_one(i, _row(state, i))
        if self.noise > 0:
            out[..., :6] += self.rng.normal(0.0, self.noise, size=out[..., :6].shape).astype(np.float32)
        return out

    def _act_one(self, i: int, st: Mapping[str, Any]) -> np.ndarray:
        pl = self.plans[i]
        target = np.asarray(st["sim"]["target_pos"], dtype=np.float64)
        target_orn = np.asarray(st["sim"]["target_orn"], dtype=np.float64)
        tcp = np.asarray(st["robot_obs"][:3], dtype=np.float64)
        a = np.zeros(protocol.ACTION_DIM, np.float32)
        a[6] = OPEN if st["robot_obs"][14] > 0 else CLOSE
        while pl.k < len(pl.phases):
            ph = pl.phases[pl.k]
            goal = ph.goal(st)
            done = (ph.tol > 0 and np.linalg.norm(goal - tcp) < ph.tol) or pl.steps >= ph.steps
            if ph.until is not None and ph.until(st):
                done = True
            if not done:
                break
            pl.k += 1
            pl.steps = 0
        if pl.k >= len(pl.phases):
            if pl.phases and pl.retries < self.retries:  # the oracle has not said "done": try once more
                self._start(i, pl.task, st, pl.retries + 1)
                return self._act_one(i, st)
            return a  # nothing left to do: stand still (the chain loop times the subtask out)
        ph = pl.phases[pl.k]
        pl.steps += 1
        goal = ph.goal(st)
        a[:3] = np.clip((goal - target) * protocol.POS_SCALE, -ph.speed, ph.speed)
        want = pl.orn.copy()
        if ph.yaw is not None:
            want[2] = ph.yaw(st)
        if ph.tilt is not None:
            want = want + ph.tilt
        err = (want - target_orn + np.pi) % (2 * np.pi) - np.pi
        a[3:6] = np.clip(err * protocol.ORN_SCALE, -0.5, 0.5)
        a[6] = ph.grip
        return a


def _row(state: Mapping[str, Any], i: int) -> dict[str, Any]:
    return {k: v[i] for k, v in state.items()}
