"""Chains of language tasks (CALVIN's multistep sequences): a symbolic state, task conditions and effects,
and a sampler drawing feasible chains of length N from a start state (a fixed seed gives a fixed list).

As in CALVIN, a task is feasible only in certain symbolic states (the drawer must be closed to be opened,
a lifted block must be placed before anything else, ...). On top of CALVIN's conditions we check the
geometry the experts need (room to push a block 13 cm, a free slot in the open compartment or drawer).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from vampo.envs.tabletop import scene as S
from vampo.envs.tabletop.experts import PUSH_DIST, free_table_spot
from vampo.envs.tabletop.physics import held_blocks, resting_blocks
from vampo.envs.tabletop.scene import BLOCK_NAMES, blocks_view, layout_of, sample_start_state
from vampo.envs.tabletop.tasks import CATEGORY_OF, TASK_CATEGORIES, TASKS, suite_tasks

_LOC = {
    S.SUPPORT_TABLE: "table",
    S.SUPPORT_SLIDER_L: "slider_left",
    S.SUPPORT_SLIDER_R: "slider_right",
    S.SUPPORT_DRAWER: "drawer",
    S.SUPPORT_LID: "lid",
}


@dataclass
class SymbolicState:
    """CALVIN's symbolic scene state plus the block positions the experts need."""

    led: int
    lightbulb: int
    drawer: str  # "open" | "closed"
    slider: str  # "left" | "right": where the lid is
    loc: list[str]  # per block: table, slider_left, slider_right, drawer, grasped, stacked, lid, other
    xy: list[np.ndarray]  # per block (2,)
    on: list[int] = field(default_factory=lambda: [-1, -1, -1])  # block below a stacked block

    @property
    def grasped(self) -> int:
        return self.loc.index("grasped") if "grasped" in self.loc else -1

    def open_compartment(self) -> str:
        return "slider_right" if self.slider == "left" else "slider_left"

    def covered(self, b: int) -> bool:
        return any(self.loc[j] == "stacked" and self.on[j] == b for j in range(S.NUM_BLOCKS))


def symbolic_state(state: Mapping[str, np.ndarray], scene: str) -> SymbolicState:
    """The symbolic state of one env."""
    robot = np.asarray(state["robot_obs"], np.float64).reshape(1, -1)
    sc = np.asarray(state["scene_obs"], np.float64).reshape(1, -1)
    lay = layout_of(scene)
    held = held_blocks(robot, sc)[0]
    rest, code = resting_blocks(robot, sc, lay)
    b6 = blocks_view(sc)[0]
    loc, on = [], []
    for j in range(S.NUM_BLOCKS):
        if held[j]:
            loc.append("grasped")
            on.append(-1)
        elif rest[0, j] and code[0, j] >= S.SUPPORT_BLOCK0:
            loc.append("stacked")
            on.append(int(code[0, j] - S.SUPPORT_BLOCK0))
        else:
            loc.append(_LOC.get(int(code[0, j]), "other") if rest[0, j] else "other")
            on.append(-1)
    return SymbolicState(
        led=int(sc[0, S.LED] > 0.5),
        lightbulb=int(sc[0, S.LIGHTBULB] > 0.5),
        drawer="open" if sc[0, S.DRAWER] > S.DRAWER_MAX / 2 else "closed",
        slider="left" if sc[0, S.SLIDER] < S.SLIDER_MAX / 2 else "right",
        loc=loc,
        xy=[b6[j, :2].copy() for j in range(S.NUM_BLOCKS)],
        on=on,
    )


def _push_ok(st: SymbolicState, b: int, d: float) -> bool:
    x, y = st.xy[b]
    x_goal = x + d * PUSH_DIST
    if not (S.FREE_TABLE[0][0] + 0.005 <= x_goal <= S.FREE_TABLE[0][1] - 0.005):
        return False
    if not (S.WS_LO[0] + 0.01 <= x - d * 0.075 <= S.WS_HI[0] - 0.01):
        return False
    lo, hi = sorted((x - d * 0.11, x_goal + d * 0.06))
    for c in range(S.NUM_BLOCKS):
        if c != b and st.loc[c] in ("table", "stacked"):
            xc, yc = st.xy[c]
            if abs(yc - y) < 0.075 and lo < xc < hi:
                return False
    return True


def _count(st: SymbolicState, where: str) -> int:
    return sum(loc == where for loc in st.loc)


def _stack_target(st: SymbolicState) -> int:
    for c in range(S.NUM_BLOCKS):
        if st.loc[c] == "table" and not st.covered(c):
            return c
    return -1


def feasible(st: SymbolicState, task: str) -> bool:
    """CALVIN's condition of `task` on the symbolic state (plus the geometry the experts need)."""
    cat = CATEGORY_OF[task]
    g = st.grasped
    if task in ("place_in_slider", "place_in_drawer", "stack_block"):
        if g < 0:
            return False
        if task == "place_in_slider":
            return _count(st, st.open_compartment()) < 2
        if task == "place_in_drawer":
            return st.drawer == "open" and _count(st, "drawer") < 2
        return _stack_target(st) >= 0
    if g >= 0:
        return False
    if cat in ("rotate", "push", "lift"):
        b = BLOCK_NAMES.index(task.split("_")[1])
        src = st.loc[b]
        if cat == "rotate":
            return src == "table" and not st.covered(b)
        if cat == "push":
            return src == "table" and not st.covered(b) and _push_ok(st, b, 1.0 if task.endswith("right") else -1.0)
        where = task.split("_")[-1]
        if where == "table":
            return src == "table" and not st.covered(b)
        if where == "slider":
            return src == st.open_compartment()
        return src == "drawer" and st.drawer == "open"
    if task == "unstack_block":
        return "stacked" in st.loc
    if cat == "drawer":
        return st.drawer == ("closed" if task == "open_drawer" else "open")
    if cat == "slider":
        return st.slider == ("right" if task == "move_slider_left" else "left")
    on = task.startswith("turn_on")
    value = st.led if cat == "led" else st.lightbulb
    return value == (0 if on else 1)


def apply(st: SymbolicState, task: str, scene: str) -> SymbolicState:
    """The symbolic effect of `task` (assumed feasible)."""
    st = copy.deepcopy(st)
    cat = CATEGORY_OF[task]
    lay = layout_of(scene)
    g = st.grasped
    if cat == "push":
        b = BLOCK_NAMES.index(task.split("_")[1])
        st.xy[b] = st.xy[b] + np.array([PUSH_DIST if task.endswith("right") else -PUSH_DIST, 0.0])
    elif cat == "lift":
        b = BLOCK_NAMES.index(task.split("_")[1])
        st.loc[b] = "grasped"
    elif task == "place_in_slider":
        st.loc[g] = st.open_compartment()
        slider = np.array([0.0 if st.slider == "left" else S.SLIDER_MAX])
        slots = lay.slider_slots(slider)[0]
        st.xy[g] = slots[_count(st, st.loc[g]) - 1]
    elif task == "place_in_drawer":
        st.loc[g] = "drawer"
        st.xy[g] = lay.drawer_slots(np.array([S.DRAWER_MAX]))[0][_count(st, "drawer") - 1]
    elif task == "stack_block":
        c = _stack_target(st)
        st.loc[g], st.on[g], st.xy[g] = "stacked", c, st.xy[c].copy()
    elif task == "unstack_block":
        t = st.loc.index("stacked")
        others = [st.xy[j] for j in range(S.NUM_BLOCKS) if j != t and st.loc[j] == "table"]
        st.loc[t], st.on[t], st.xy[t] = "table", -1, free_table_spot(others)
    elif cat == "drawer":
        st.drawer = "open" if task == "open_drawer" else "closed"
    elif cat == "slider":
        st.slider = "left" if task == "move_slider_left" else "right"
    elif cat == "led":
        st.led = int(task.startswith("turn_on"))
    elif cat == "lightbulb":
        st.lightbulb = int(task.startswith("turn_on"))
    return st


def feasible_tasks(state: Mapping[str, np.ndarray] | SymbolicState, scene: str) -> list[str]:
    st = state if isinstance(state, SymbolicState) else symbolic_state(state, scene)
    return [t for t in TASKS if feasible(st, t)]


def sample_chain(
    state: Mapping[str, np.ndarray],
    scene: str,
    length: int,
    rng: np.random.Generator,
    allow_repeats: bool = False,
    suite: str = "all",
) -> tuple[str, ...] | None:
    """A feasible chain of `length` tasks of `suite` from `state` (category first, then task, uniformly), or None.

    Without repeats where possible, as CALVIN; a chain longer than the suite allows (L-CALVIN's 10 on the 8 fixture
    tasks) repeats tasks."""
    start = symbolic_state(state, scene)
    pool = set(suite_tasks(suite))
    cats_of = {c: [t for t in ts if t in pool] for c, ts in TASK_CATEGORIES.items()}
    cats_of = {c: ts for c, ts in cats_of.items() if ts}

    def dfs(st: SymbolicState, chain: list[str], budget: list[int]) -> list[str] | None:
        if len(chain) == length:
            return chain

        def ok(t: str) -> bool:
            return feasible(st, t) and (allow_repeats or t not in chain)

        cats = [c for c, ts in cats_of.items() if any(ok(t) for t in ts)]
        for c in rng.permutation(cats):
            options = [t for t in cats_of[c] if ok(t)]
            for t in rng.permutation(options):
                budget[0] -= 1
                if budget[0] < 0:
                    return None
                out = dfs(apply(st, str(t), scene), chain + [str(t)], budget)
                if out is not None:
                    return out
        return None

    out = dfs(start, [], [2000])
    if out is None and not allow_repeats:
        return sample_chain(state, scene, length, rng, allow_repeats=True, suite=suite)
    return None if out is None else tuple(out)


def eval_sequences(
    num: int, length: int = 5, scenes: str | Sequence[str] = "D", seed: int = 0, suite: str = "all"
) -> list[tuple[str, dict[str, np.ndarray], tuple[str, ...]]]:
    """CALVIN's evaluation list: `num` (scene, start state, chain of `suite`'s tasks) triples; a fixed seed gives a
    fixed list. Scenes take turns, so a batch of chains mixes them."""
    names = [scenes] if isinstance(scenes, str) else list(scenes)
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < num:
        scene = names[len(out) % len(names)]
        state = sample_start_state(scene, rng)
        chain = sample_chain(state, scene, length, rng, suite=suite)
        if chain is not None:
            out.append((scene, state, chain))
    return out


def start_state_for_task(task: str, scene: str, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """A random start state in which `task` is feasible (a held or stacked block is set up when needed)."""
    for _ in range(1000):
        st = sample_start_state(scene, rng)
        sym = symbolic_state(st, scene)
        table = [j for j in range(S.NUM_BLOCKS) if sym.loc[j] == "table"]
        if task in ("place_in_slider", "place_in_drawer", "stack_block") and table:
            st = with_held_block(st, int(rng.choice(table)))
            sym = symbolic_state(st, scene)
        elif task == "unstack_block" and len(table) >= 2:
            top, bottom = rng.choice(table, 2, replace=False)
            b6 = st["scene_obs"][S.BLOCK0 :].reshape(S.NUM_BLOCKS, 6)
            b6[top, :3] = (b6[bottom, 0], b6[bottom, 1], 3 * S.BLOCK_HALF)
            sym = symbolic_state(st, scene)
        if feasible(sym, task):
            return st
    raise ValueError(f"could not find a start state for {task!r} in scene {scene!r}")


def with_held_block(state: Mapping[str, np.ndarray], b: int, height: float = 0.125) -> dict[str, np.ndarray]:
    """The same state with block b held by the gripper `height` above the table (what a lift leaves)."""
    robot = np.array(state["robot_obs"], np.float64)
    sc = np.array(state["scene_obs"], np.float64)
    b6 = sc[S.BLOCK0 :].reshape(S.NUM_BLOCKS, 6)
    b6[b, 2] = height
    robot[S.TCP] = b6[b, :3]
    robot[S.YAW] = b6[b, 5]
    robot[S.WIDTH] = 2 * S.BLOCK_HALF
    robot[S.GRIP_ACTION] = -1.0
    robot[S.JOINTS] = S.synthetic_joints(robot[None, S.TCP], robot[None, S.YAW])[0]
    return {"robot_obs": robot, "scene_obs": sc}
