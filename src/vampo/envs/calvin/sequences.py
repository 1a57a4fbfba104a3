"""CALVIN's evaluation chains and start states, implemented here (used when calvin_agent is not installed).

CALVIN's evaluation (`calvin_agent/evaluation/multistep_sequences.py` and `utils.py`) describes the scene by a
small symbolic state — two lights (0/1), the sliding door (left/right), the drawer (open/closed), where each of the
three blocks is, and whether a block is held — and each of its 34 tasks by the symbolic states it may start from
and the state it leaves. Its 1000 evaluation chains are drawn per symbolic start state, and each start state is
turned into a `robot_obs` / `scene_obs` pair with a fixed robot pose, fixed block places and block yaws drawn with
a seed hashed from the start state. This module re-implements that protocol in its own code:

* `successors(state, task)` — the task's symbolic preconditions and effects (CALVIN's task table, as rules);
* `calvin_chains(n)` — CALVIN's draw of n 5-task chains: for start state i, numpy's legacy generator seeded i draws
  5 distinct tasks until a chain is valid (every task has exactly one successor state, no two tasks of the same
  category), then the list is shuffled with seed 0; it reproduces `get_sequences(n)` draw for draw;
* `long_chains(n, 10)` — chains of 10 (L-CALVIN) by our own sampler (see its docstring: not the official list);
* `initial_state(condition)` — `get_env_state_for_initial_condition`: the same constants and the same seeded draws
  (the seed is FNV-1 (32 bit, offset 0) of the UTF-16-LE text of the condition's values, as `pyhash.fnv1_32`).

Everything here is numpy only; `tests/envs/test_calvin_sequences.py` checks the rules and draws, and
`tests/envs/test_calvin_real.py` checks the task names against calvin_env's own task config.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

BLOCKS = ("red_block", "blue_block", "pink_block")
LIGHTS = ("lightbulb", "led")

# CALVIN's 34 tasks, in the order of calvin_env's conf/tasks/new_playtable_tasks.yaml (the draw depends on it).
TASKS: tuple[str, ...] = (
    *(f"rotate_{c}_block_{d}" for c in ("red", "blue", "pink") for d in ("right", "left")),
    *(f"push_{c}_block_{d}" for c in ("red", "blue", "pink") for d in ("right", "left")),
    "move_slider_left", "move_slider_right", "open_drawer", "close_drawer",
    *(f"lift_{c}_block_{w}" for c in ("red", "blue", "pink") for w in ("table", "slider", "drawer")),
    "place_in_slider", "place_in_drawer", "stack_block", "unstack_block",
    "turn_on_lightbulb", "turn_off_lightbulb", "turn_on_led", "turn_off_led",
    "push_into_drawer",
)  # fmt: skip
ARTICULATED = ("open_drawer", "close_drawer", "move_slider_left", "move_slider_right", "turn_on_led", "turn_off_led",
               "turn_on_lightbulb", "turn_off_lightbulb")  # fmt: skip

# The symbolic start states of CALVIN's evaluation: every combination of these values (in this key order, which
# also fixes the hash seed of `initial_state`) with one or two blocks on the table and at most one block per
# side of the sliding cabinet.
CONDITION_VALUES: dict[str, tuple[Any, ...]] = {
    "led": (0, 1),
    "lightbulb": (0, 1),
    "slider": ("right", "left"),
    "drawer": ("closed", "open"),
    "red_block": ("table", "slider_right", "slider_left"),
    "blue_block": ("table", "slider_right", "slider_left"),
    "pink_block": ("table", "slider_right", "slider_left"),
    "grasped": (0,),
}

CALVIN_CHAIN_LEN = 5


def task_category(task: str) -> str:
    """The group a chain of CALVIN may contain only once (rotations and pushes form one group, lights another)."""
    if task not in TASKS:
        raise ValueError(f"unknown CALVIN task {task!r}")
    if task.startswith(("rotate_", "push_")) and task != "push_into_drawer":
        return "block_motion"
    if task.startswith("lift_"):
        return "lift_from_" + task.rsplit("_", 1)[1]
    if task.startswith("turn_"):
        return "lights"
    if task.startswith("place_"):
        return "place"
    return {"move_slider_left": "slider", "move_slider_right": "slider", "open_drawer": "drawer",
            "close_drawer": "drawer"}.get(task, task)  # fmt: skip


def successors(state: Mapping[str, Any], task: str) -> list[dict[str, Any]]:
    """The symbolic states `task` can lead to from `state` (empty: its precondition fails; CALVIN's task table)."""
    if task not in TASKS:
        raise ValueError(f"unknown CALVIN task {task!r}")
    s = dict(state)
    free = s["grasped"] == 0

    def then(**change: Any) -> dict[str, Any]:
        return {**s, **change}

    if task.startswith(("rotate_", "push_")) and task != "push_into_drawer":
        block = task.split("_")[1] + "_block"
        return [then()] if free and s[block] == "table" else []
    if task in ("move_slider_left", "move_slider_right"):
        goal = task.rsplit("_", 1)[1]
        return [then(slider=goal)] if free and s["slider"] != goal else []
    if task in ("open_drawer", "close_drawer"):
        goal = "open" if task == "open_drawer" else "closed"
        return [then(drawer=goal)] if free and s["drawer"] != goal else []
    if task.startswith("lift_"):
        _, colour, _, where = task.split("_")
        block = f"{colour}_block"
        if not free:
            return []
        reachable = {
            "table": s[block] == "table",
            # a block on one side of the sliding cabinet is reachable when the door is on the other side
            "slider": (s[block], s["slider"]) in (("slider_left", "right"), ("slider_right", "left")),
            "drawer": s[block] == "drawer" and s["drawer"] == "open",
        }[where]
        return [then(**{block: "grasped", "grasped": 1})] if reachable else []
    if task in ("place_in_slider", "place_in_drawer"):
        out = []
        for block in BLOCKS:
            if s[block] != "grasped" or s["grasped"] != 1:
                continue
            if task == "place_in_slider":
                out.append(then(**{block: f"slider_{s['slider']}", "grasped": 0}))
            elif s["drawer"] == "open":
                out.append(then(**{block: "drawer", "grasped": 0}))
        return out
    if task == "stack_block":
        return [then(**{top: "stacked_top", bottom: "stacked_bottom", "grasped": 0})
                for top in BLOCKS for bottom in BLOCKS
                if top != bottom and s[top] == "grasped" and s[bottom] == "table" and s["grasped"] == 1]  # fmt: skip
    if task == "unstack_block":
        return [then(**{top: "table", bottom: "table"}) for top in BLOCKS for bottom in BLOCKS
                if top != bottom and free and s[top] == "stacked_top" and s[bottom] == "stacked_bottom"]  # fmt: skip
    if task.startswith("turn_"):
        _, on_off, light = task.split("_")
        want = 0 if on_off == "on" else 1
        return [then(**{light: 1 - want})] if free and s[light] == want else []
    # push_into_drawer: the only block on the table goes into the open drawer, the other two stay in the cabinet
    out = []
    for block in BLOCKS:
        others = [s[b] for b in BLOCKS if b != block]
        if free and s[block] == "table" and s["drawer"] == "open" and all(o in ("slider_left", "slider_right")
                                                                          for o in others):  # fmt: skip
            out.append(then(**{block: "drawer"}))
    return out


def chain_end(state: Mapping[str, Any], chain: Sequence[str]) -> dict[str, Any] | None:
    """The symbolic state after `chain`, or None when some task has not exactly one successor."""
    s = dict(state)
    for task in chain:
        nxt = successors(s, task)
        if len(nxt) != 1:
            return None
        s = nxt[0]
    return s


def valid_calvin_chain(state: Mapping[str, Any], chain: Sequence[str]) -> bool:
    """CALVIN's test of a drawn chain: every task has one successor, and no task category comes twice."""
    cats = [task_category(t) for t in chain]
    return len(set(cats)) == len(cats) and chain_end(state, chain) is not None


def initial_conditions() -> list[dict[str, Any]]:
    """CALVIN's 192 symbolic start states, in its order (a product over `CONDITION_VALUES`, filtered)."""
    out = []
    for values in itertools.product(*CONDITION_VALUES.values()):
        blocks = values[4:7]
        if blocks.count("table") in (1, 2) and blocks.count("slider_right") < 2 and blocks.count("slider_left") < 2:
            out.append(dict(zip(CONDITION_VALUES, values, strict=True)))
    return out


def _per_state(n: int, states: int) -> list[int]:
    return [len(part) for part in np.array_split(np.arange(n), states)]


def _state_key(state: Mapping[str, Any]) -> tuple[Any, ...]:
    return tuple(state[k] for k in CONDITION_VALUES)


@functools.cache
def _next_key(key: tuple[Any, ...], task: int) -> tuple[Any, ...] | None:
    """The one successor of a symbolic state (as a tuple) under TASKS[task], or None (none or several)."""
    nxt = successors(dict(zip(CONDITION_VALUES, key, strict=True)), TASKS[task])
    return _state_key(nxt[0]) if len(nxt) == 1 else None


_CATEGORY_IDS = {c: i for i, c in enumerate(dict.fromkeys(task_category(t) for t in TASKS))}
_TASK_CATEGORY = np.array([_CATEGORY_IDS[task_category(t)] for t in TASKS])


def draw_state_chains(i: int, count: int) -> list[tuple[int, ...]]:
    """The first `count` valid 5-chains (task indices) of start state i's stream: legacy numpy seeded i."""
    start = _state_key(initial_conditions()[i])
    rng = np.random.RandomState(i)
    found: list[tuple[int, ...]] = []
    while len(found) < count:
        pick = rng.permutation(len(TASKS))[:CALVIN_CHAIN_LEN]  # = rng.choice(TASKS, 5, replace=False)
        if len(set(_TASK_CATEGORY[pick].tolist())) < CALVIN_CHAIN_LEN:
            continue
        key: tuple[Any, ...] | None = start
        for t in pick.tolist():
            key = _next_key(key, t)
            if key is None:
                break
        else:
            found.append(tuple(pick.tolist()))
    return found


@functools.lru_cache(maxsize=8)
def _calvin_chains(n: int) -> tuple[tuple[int, tuple[str, ...]], ...]:
    from vampo.envs.calvin._chain_table import CHAINS_PER_STATE, decode

    counts = _per_state(n, len(initial_conditions()))
    drawn: list[tuple[int, tuple[str, ...]]] = []
    for i, count in enumerate(counts):
        # the draws are a prefix of each state's stream: the table holds the first CHAINS_PER_STATE of them
        picks = decode(i)[:count] if count <= CHAINS_PER_STATE else draw_state_chains(i, count)
        drawn += [(i, tuple(TASKS[t] for t in pick)) for pick in picks]
    order = list(range(len(drawn)))
    np.random.RandomState(0).shuffle(order)  # the same permutation CALVIN's shuffle of its list applies
    return tuple(drawn[j] for j in order)


def calvin_chains(n: int = 1000) -> list[tuple[dict[str, Any], tuple[str, ...]]]:
    """CALVIN's n evaluation chains of 5 as (symbolic start state, tasks), in CALVIN's order."""
    if n < 1:
        raise ValueError(f"number of chains must be >= 1, got {n}")
    states = initial_conditions()
    return [(dict(states[i]), chain) for i, chain in _calvin_chains(n)]


def long_chains(n: int, length: int = 10, seed: int = 0) -> list[tuple[dict[str, Any], tuple[str, ...]]]:
    """n chains of `length` tasks (L-CALVIN: 10) from CALVIN's start states, by our own sampler.

    Start states are spread over CALVIN's 192 as for the 5-chains. A chain is built task by task: each next task
    is drawn uniformly among those with exactly one successor from the current symbolic state, not yet in the
    chain, and not of the previous task's category; a dead end redraws the chain. CALVIN's rule of one task per
    category cannot fill 10 places, so it is relaxed to these two rules. The official L-CALVIN list (Long-VLA)
    is not public here: chains, and so scores, are comparable between our runs, not with published L-CALVIN tables.
    """
    if n < 1 or length < 1:
        raise ValueError(f"need n >= 1 and length >= 1, got n={n}, length={length}")
    states = initial_conditions()
    out = []
    k = 0
    for i, (state, count) in enumerate(zip(states, _per_state(n, len(states)), strict=True)):
        for _ in range(count):
            rng = np.random.default_rng([seed, i, k])
            k += 1
            for _attempt in range(1000):
                chain = _draw_chain(state, length, rng)
                if chain is not None:
                    out.append((dict(state), chain))
                    break
            else:  # pragma: no cover - every start state has long chains
                raise RuntimeError(f"no chain of {length} tasks found from start state {state}")
    order = np.random.default_rng([seed, n, length]).permutation(len(out))
    return [out[j] for j in order]


def _draw_chain(state: dict[str, Any], length: int, rng: np.random.Generator,
                allowed: Sequence[str] = TASKS) -> tuple[str, ...] | None:  # fmt: skip
    chain: list[str] = []
    s = state
    for _ in range(length):
        last = task_category(chain[-1]) if chain else None
        options = [t for t in allowed if t not in chain and task_category(t) != last and len(successors(s, t)) == 1]
        if not options:
            return None
        task = options[int(rng.integers(len(options)))]
        chain.append(task)
        s = successors(s, task)[0]
    return tuple(chain)


# ------------------------------------------------------------------------------------------- start states

# The robot's evaluation start pose (robot_obs: tcp xyz, tcp euler, gripper width, 7 joints, gripper action).
EVAL_ROBOT_OBS = np.array([
    0.02586889, -0.2313129, 0.5712808, 3.09045411, -0.02908596, 1.50013585, 0.07999963,
    -1.21779124, 1.03987629, 2.11978254, -2.34205014, -0.87015899, 1.64119093, 0.55344928, 1.0,
])  # fmt: skip
_BLOCK_AT = {  # block centres (x, y, z) by symbolic place
    "slider_left": (-2.40851662e-01, 9.24044687e-02, 4.60990009e-01),
    "slider_right": (7.03416330e-02, 9.24044687e-02, 4.60990009e-01),
}
_TABLE_SPOTS = ((5.00000896e-02, -1.20000177e-01, 4.59990009e-01), (2.29995412e-01, -1.19995140e-01, 4.59990010e-01))
_YAW_RANGE = (np.pi / 2 - np.pi / 8, np.pi / 2 + np.pi / 8)
SLIDER_LEFT, DRAWER_OPEN, SWITCH_ON = 0.28, 0.22, 0.088  # joint states for slider=left, drawer=open, lightbulb=1


def fnv1_32_bytes(data: bytes, h: int = 0) -> int:
    """FNV-1, 32 bit, from offset basis `h` (pyhash's default seed is 0, not FNV's 2166136261)."""
    for byte in data:
        h = (h * 0x01000193) & 0xFFFFFFFF
        h ^= byte
    return h


def fnv1_32(text: str) -> int:
    """What `pyhash.fnv1_32()(text)` returns for a Python 3 str: FNV-1 of its UTF-16-LE bytes (pyhash hashes a
    str as UTF-16 without the byte-order mark)."""
    return fnv1_32_bytes(text.encode("utf-16-le"))


def condition_seed(condition: Mapping[str, Any]) -> int:
    """The seed CALVIN hashes from a start state: the text of its values, e.g. "dict_values([0, 1, 'left', …])"."""
    return fnv1_32(str({k: condition[k] for k in CONDITION_VALUES}.values()))


def initial_state(condition: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """(robot_obs (15,), scene_obs (24,)) for a symbolic start state, as CALVIN's evaluation resets the env."""
    missing = [k for k in CONDITION_VALUES if k not in condition]
    if missing:
        raise ValueError(f"start state {dict(condition)} lacks {missing}")
    rng = np.random.RandomState(condition_seed(condition))
    table = [np.array(p) for p in _TABLE_SPOTS]
    rng.shuffle(table)
    scene = np.zeros(24)
    scene[0] = SLIDER_LEFT if condition["slider"] == "left" else 0.0
    scene[1] = DRAWER_OPEN if condition["drawer"] == "open" else 0.0
    scene[3] = SWITCH_ON if condition["lightbulb"] == 1 else 0.0
    scene[4] = condition["lightbulb"]
    scene[5] = condition["led"]
    red, blue, pink = (condition[b] for b in BLOCKS)
    # a block on the table takes the first spot unless the red block is on the table too (red first, pink second)
    places = {
        "red_block": _BLOCK_AT.get(red, table[0]),
        "blue_block": _BLOCK_AT.get(blue, table[1] if red == "table" else table[0]),
        "pink_block": _BLOCK_AT.get(pink, table[1]),
    }
    for j, block in enumerate(BLOCKS):
        scene[6 + 6 * j : 9 + 6 * j] = places[block]
        scene[11 + 6 * j] = rng.uniform(*_YAW_RANGE)
    return EVAL_ROBOT_OBS.copy(), scene


# Scene D's surfaces (calvin_env conf/scene/calvin_scene_D.yaml, x and y ranges): the frame of the constants above.
D_SURFACES: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {
    "table": ((0.0, -0.15), (0.35, -0.03)),
    "slider_left": ((-0.32, 0.05), (-0.16, 0.12)),
    "slider_right": ((-0.05, 0.05), (0.13, 0.12)),
}


def place_in_scene(scene_obs: np.ndarray, surfaces: Mapping[str, Any], order: Sequence[str] = BLOCKS) -> np.ndarray:
    """A start state given in scene D's frame with each block on the same surface of another scene (A–C).

    CALVIN evaluates on D only, and its start-state constants are D's. For the other scenes (whose table, cabinet
    and compartments sit elsewhere) each block keeps its surface (table, left or right compartment) and its
    relative x on it: x is mapped affinely from D's x range of that surface onto the scene's; y, z, yaw stay.
    `order` is the scene's order of the blocks in scene_obs (D: red, blue, pink; A and C list them otherwise).
    The identity for scene D's own surfaces and order.
    """
    src = np.array(scene_obs, dtype=np.float64)
    out = src.copy()
    for j, block in enumerate(BLOCKS):
        pose = src[6 + 6 * j : 12 + 6 * j].copy()
        for name, ((x0, y0), (x1, y1)) in D_SURFACES.items():
            if x0 - 0.01 <= pose[0] <= x1 + 0.01 and y0 - 0.01 <= pose[1] <= y1 + 0.01:
                lo, hi = (np.asarray(c, dtype=np.float64) for c in surfaces[name])
                pose[0] = lo[0] + (pose[0] - x0) / (x1 - x0) * (hi[0] - lo[0])
                break
        k = list(order).index(block)
        out[6 + 6 * k : 12 + 6 * k] = pose
    return out


def draw_chain(state: Mapping[str, Any], length: int, rng: np.random.Generator, allowed: Sequence[str] = TASKS,
               attempts: int = 100) -> tuple[str, ...] | None:  # fmt: skip
    """A chain of up to `length` tasks from `allowed` by `long_chains`' rules (the longest found if none is full)."""
    best: tuple[str, ...] = ()
    for _ in range(attempts):
        for k in range(length, 0, -1):
            chain = _draw_chain(dict(state), k, rng, allowed)
            if chain is not None:
                if k == length:
                    return chain
                best = chain if len(chain) > len(best) else best
                break
    return best or None


def conditions_for(task: str, count: int, seed: int = 0) -> list[dict[str, Any]]:
    """`count` CALVIN start states from which `task` can start: all different while there are enough (a seeded
    permutation of them, seeded by (seed, task)), then the permutation again."""
    ok = [c for c in initial_conditions() if successors(c, task)]
    if not ok:
        raise ValueError(f"task {task!r} cannot start from any of CALVIN's start states (it needs a held block "
                         "or a stack: evaluate it inside a chain)")  # fmt: skip
    order = np.random.default_rng([seed, TASKS.index(task)]).permutation(len(ok))
    return [dict(ok[int(order[i % len(ok)])]) for i in range(count)]
