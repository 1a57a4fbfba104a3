"""Scripted experts for every task: closed-loop phase programs evaluated for N envs at once.

At the start of a subtask `begin` compiles, per env, a short program of phases (go above the block, descend,
close until it is held, lift, ...). Each phase's target is recomputed every step from the current state
(block, handle and knob positions), a phase ends when its condition on the state holds, and a phase whose
grasp or handle was lost jumps back to its retry phase, so the experts recover from their own noise.
`act` returns one action batch for all envs; Gaussian action noise and a per-subtask speed (from the
numpy Generator passed in) make the demonstrations vary. The speed is a hidden variable (what the expert does is
then not a function of what is observed); `speed=(1, 1)` makes it Markovian up to the i.i.d. noise.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from vampo.envs.tabletop import scene as S
from vampo.envs.tabletop.physics import held_blocks, resting_blocks
from vampo.envs.tabletop.scene import BLOCK_NAMES, LayoutBatch, blocks_view, wrap_angle
from vampo.envs.tabletop.tasks import CATEGORY_OF, task_id

# phase types
DONE, GOTO, GRASP, RELEASE, DRAG, PUSH, ROTATE, PRESS, CLOSE = range(9)
# references
SELF, BLOCK, HANDLE, KNOB, BUTTON, SWITCH, POINT = 0, 1, 4, 5, 6, 7, 8  # BLOCK + j for block j
# z modes: absolute tcp z, relative to the reference, absolute z of the held block
Z_ABS, Z_REL, Z_HELD = range(3)
OPEN, CLOSED = 1.0, -1.0
MAX_PHASES = 10
MAX_RETRIES = 4
PUSH_DIST = 0.13
ROTATE_BY = np.deg2rad(80.0)
XY_TOL, Z_TOL, YAW_TOL = 0.005, 0.005, 0.05
SPEED = (0.65, 1.0)  # per-subtask speed limit range of the demonstrations


def _phase(kind, ref=SELF, z=0.0, zmode=Z_REL, held_xy=False, ofs=(0.0, 0.0), yaw=0.0, grip=OPEN, val=0.0,
           fix=0, need=False, retry=-1, point=(0.0, 0.0, 0.0)):  # fmt: skip
    return dict(kind=kind, ref=ref, z=z, zmode=zmode, held_xy=held_xy, ofs=ofs, yaw=yaw, grip=grip, val=val,
                fix=fix, need=need, retry=retry, point=point)  # fmt: skip


def slot_free(slots: np.ndarray, blocks_xy: np.ndarray, exclude: int = -1) -> np.ndarray:
    """Which of the slots (2, 2) are free of the other blocks (3, 2): (2,) bool."""
    d = np.hypot(slots[:, None, 0] - blocks_xy[None, :, 0], slots[:, None, 1] - blocks_xy[None, :, 1])
    if exclude >= 0:
        d[:, exclude] = np.inf
    return (d > 0.04).all(-1)


def free_table_spot(others_xy: Sequence[np.ndarray]) -> np.ndarray:
    """A deterministic free spot on the table: the grid point farthest from the given block positions."""
    xs = np.linspace(S.FREE_TABLE[0][0] + 0.03, S.FREE_TABLE[0][1] - 0.03, 9)
    ys = np.linspace(S.FREE_TABLE[1][0] + 0.02, S.FREE_TABLE[1][1] - 0.02, 5)
    grid = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    if len(others_xy) == 0:
        return grid[len(grid) // 2]
    o = np.asarray(others_xy).reshape(-1, 2)
    dmin = np.hypot(grid[:, None, 0] - o[None, :, 0], grid[:, None, 1] - o[None, :, 1]).min(-1)
    return grid[int(np.argmax(dmin - 1e-3 * np.abs(grid[:, 0])))]


def stack_target(rest_code: np.ndarray, resting: np.ndarray, held: int) -> int:
    """The block a held block is stacked onto: the first other block resting on the table with nothing on it."""
    for c in range(S.NUM_BLOCKS):
        free_top = not any(resting[j] and rest_code[j] == S.SUPPORT_BLOCK0 + c for j in range(S.NUM_BLOCKS))
        if c != held and resting[c] and rest_code[c] == S.SUPPORT_TABLE and free_top:
            return c
    return -1


class TabletopExpert:
    """Batched scripted expert: `begin(state, tasks)` at each subtask start, then `act(state)` every step.

    `speed` (lo, hi): each subtask's speed limit is drawn uniformly from it (1 = full speed)."""

    def __init__(self, scenes: str | Sequence[str] | LayoutBatch, num_envs: int | None = None,
                 noise: float = 0.1, rng: np.random.Generator | None = None,
                 speed: tuple[float, float] = SPEED):  # fmt: skip
        if not 0 < speed[0] <= speed[1] <= 1:
            raise ValueError(f"expert speed range must satisfy 0 < lo <= hi <= 1, got {tuple(speed)}")
        self.speed_range = (float(speed[0]), float(speed[1]))
        if isinstance(scenes, LayoutBatch):
            self.layout = scenes
        else:
            names = [scenes] * (num_envs or 1) if isinstance(scenes, str) else list(scenes)
            self.layout = LayoutBatch(names)
        self.n = len(self.layout)
        self.noise = noise
        self.rng = rng if rng is not None else np.random.default_rng(0)
        n, p = self.n, MAX_PHASES
        self.kind = np.zeros((n, p), int)
        self.ref = np.zeros((n, p), int)
        self.z = np.zeros((n, p))
        self.zmode = np.zeros((n, p), int)
        self.held_xy = np.zeros((n, p), bool)
        self.ofs = np.zeros((n, p, 2))
        self.yaw = np.zeros((n, p))
        self.grip = np.ones((n, p))
        self.val = np.zeros((n, p))
        self.fix = np.zeros((n, p), int)
        self.need = np.zeros((n, p), bool)
        self.retry = np.full((n, p), -1)
        self.point = np.zeros((n, p, 3))
        self.ptr = np.zeros(n, int)
        self.block = np.full(n, -1)
        self.speed = np.ones(n)
        self.retries = np.zeros(n, int)
        self.failed = np.zeros(n, bool)

    @property
    def done(self) -> np.ndarray:
        """(N,) bool: the env's program has finished (or given up)."""
        return self.kind[np.arange(self.n), self.ptr] == DONE

    def begin(self, state: Mapping[str, np.ndarray], tasks: Sequence[str | None], mask: np.ndarray | None = None):
        """Compile the program of `tasks[i]` for every env i in `mask` (all by default) from the current state."""
        robot = np.asarray(state["robot_obs"], np.float64).reshape(self.n, -1)
        scene = np.asarray(state["scene_obs"], np.float64).reshape(self.n, -1)
        if len(tasks) != self.n:
            raise ValueError(f"got {len(tasks)} tasks for {self.n} envs")
        idx = np.arange(self.n) if mask is None else np.flatnonzero(mask)
        held = held_blocks(robot, scene)
        resting, code = resting_blocks(robot, scene, self.layout)
        for i in idx:
            task = tasks[i]
            phases, block = (
                ([], -1) if task is None else self._program(i, task, robot[i], scene[i], held[i], resting[i], code[i])
            )
            if len(phases) >= MAX_PHASES:
                raise AssertionError(f"program of {task} too long")
            phases = phases + [_phase(DONE)] * (MAX_PHASES - len(phases))
            for j, ph in enumerate(phases):
                for key in (
                    "kind",
                    "ref",
                    "z",
                    "zmode",
                    "held_xy",
                    "ofs",
                    "yaw",
                    "grip",
                    "val",
                    "fix",
                    "need",
                    "retry",
                    "point",
                ):
                    getattr(self, key)[i, j] = ph[key]
            self.ptr[i] = 0
            self.block[i] = block
            self.speed[i] = self.rng.uniform(*self.speed_range)  # one draw either way: streams stay aligned
            self.retries[i] = 0
            self.failed[i] = False

    def _program(self, i, task, robot, scene, held, resting, code):
        task_id(task)
        lay = self.layout.subset([i])
        b6 = scene[S.BLOCK0 :].reshape(S.NUM_BLOCKS, 6)
        g_yaw = robot[S.YAW]
        zs = S.Z_SAFE

        def align(b):  # gripper yaw closest to the current one that is parallel to a block face
            k = np.round((g_yaw - b6[b, 5]) / (np.pi / 2))
            return wrap_angle(b6[b, 5] + k * np.pi / 2)

        def pick(b, ya, lift_to):
            return [
                _phase(GOTO, SELF, zs, Z_ABS, yaw=ya, grip=OPEN),
                _phase(GOTO, BLOCK + b, zs, Z_ABS, yaw=ya, grip=OPEN),
                _phase(GOTO, BLOCK + b, 0.0, Z_REL, yaw=ya, grip=OPEN),
                _phase(GRASP, BLOCK + b, 0.0, Z_REL, yaw=ya, grip=CLOSED, retry=0),
                _phase(GOTO, SELF, lift_to, Z_ABS, yaw=ya, grip=CLOSED, need=True, retry=0),
            ]

        def put(p, ya, pre=()):  # carry the held block above point p and release it just above p
            return [
                *pre,
                _phase(GOTO, SELF, zs, Z_ABS, yaw=ya, grip=CLOSED, need=True),
                _phase(GOTO, POINT, zs, Z_ABS, held_xy=True, yaw=ya, grip=CLOSED, need=True, point=p),
                _phase(GOTO, POINT, p[2] + 0.012, Z_HELD, held_xy=True, yaw=ya, grip=CLOSED, need=True, point=p),
                _phase(RELEASE, SELF, 0.0, Z_REL, yaw=ya, grip=OPEN),
                _phase(GOTO, SELF, zs, Z_ABS, yaw=ya, grip=OPEN),
            ]

        def fixture(ref, fix, target, ya):
            return [
                _phase(GOTO, SELF, zs, Z_ABS, yaw=ya, grip=OPEN),
                _phase(GOTO, ref, zs, Z_ABS, yaw=ya, grip=OPEN),
                _phase(GOTO, ref, 0.0, Z_REL, yaw=ya, grip=OPEN),
                _phase(CLOSE, ref, 0.0, Z_REL, yaw=ya, grip=CLOSED),
                _phase(DRAG, ref, 0.0, Z_REL, yaw=ya, grip=CLOSED, val=target, fix=fix, retry=0),
                _phase(RELEASE, SELF, 0.0, Z_REL, yaw=ya, grip=OPEN),
                _phase(GOTO, SELF, zs, Z_ABS, yaw=ya, grip=OPEN),
            ]

        cat = CATEGORY_OF[task]
        words = task.split("_")
        b = BLOCK_NAMES.index(words[1]) if cat in ("rotate", "push", "lift") else -1
        h = int(np.flatnonzero(held)[0]) if held.any() else -1
        if cat == "lift":
            return pick(b, align(b), b6[b, 2] + 0.10), b
        if cat == "rotate":
            ya = align(b)
            d = 1.0 if words[-1] == "left" else -1.0
            return pick(b, ya, 0.0)[:4] + [
                _phase(ROTATE, SELF, 0.0, Z_REL, yaw=wrap_angle(ya + d * ROTATE_BY), grip=CLOSED, need=True, retry=0),
                _phase(RELEASE, SELF, 0.0, Z_REL, yaw=ya, grip=OPEN),
                _phase(GOTO, SELF, zs, Z_ABS, yaw=wrap_angle(ya + d * ROTATE_BY), grip=OPEN),
            ], b
        if cat == "push":
            d = 1.0 if words[-1] == "right" else -1.0
            behind = (-d * 0.075, 0.0)
            return [
                _phase(GOTO, SELF, zs, Z_ABS, grip=OPEN),  # let go of whatever the last subtask left in hand
                _phase(GOTO, SELF, zs, Z_ABS, grip=CLOSED),
                _phase(GOTO, BLOCK + b, zs, Z_ABS, ofs=behind, grip=CLOSED),
                _phase(GOTO, BLOCK + b, 0.012, Z_ABS, ofs=behind, grip=CLOSED),
                _phase(
                    PUSH,
                    BLOCK + b,
                    0.012,
                    Z_ABS,
                    ofs=(-d * 0.025, 0.0),
                    grip=CLOSED,
                    val=b6[b, 0] + d * PUSH_DIST,
                    retry=0,
                ),
                _phase(GOTO, SELF, zs, Z_ABS, grip=CLOSED),
            ], b
        if task in ("place_in_slider", "place_in_drawer", "stack_block"):
            if h < 0:
                return [], -1  # nothing held: the expert cannot do it (the chain sampler never asks)
            xy = b6[:, :2]
            if task == "stack_block":
                c = stack_target(code, resting, h)
                if c < 0:
                    return [], h
                p = (b6[c, 0], b6[c, 1], b6[c, 2] + 2 * S.BLOCK_HALF)
            else:
                slots = (
                    lay.slider_slots(scene[None, S.SLIDER])[0]
                    if task == "place_in_slider"
                    else lay.drawer_slots(scene[None, S.DRAWER])[0]
                )
                free = slot_free(slots, xy, exclude=h)
                j = int(np.argmax(free))
                z = S.BLOCK_HALF if task == "place_in_slider" else S.DRAWER_FLOOR + S.BLOCK_HALF
                p = (slots[j, 0], slots[j, 1], z)
            return put(p, g_yaw), h
        if task == "unstack_block":
            top = [j for j in range(S.NUM_BLOCKS) if resting[j] and code[j] >= S.SUPPORT_BLOCK0]
            if not top:
                return [], -1
            t = top[0]
            others = [b6[j, :2] for j in range(S.NUM_BLOCKS) if j != t and code[j] == S.SUPPORT_TABLE]
            spot = free_table_spot(others)
            ya = align(t)
            return pick(t, ya, zs) + put((spot[0], spot[1], S.BLOCK_HALF), ya)[1:], t
        if cat == "drawer":
            return fixture(HANDLE, 0, S.DRAWER_MAX if task == "open_drawer" else 0.0, np.pi / 2), -1
        if cat == "slider":
            return fixture(KNOB, 1, 0.0 if task == "move_slider_left" else S.SLIDER_MAX, 0.0), -1
        if cat == "lightbulb":
            return fixture(SWITCH, 2, S.SWITCH_MAX if task == "turn_on_lightbulb" else 0.0, 0.0), -1
        # led: press the button with the closed gripper until the LED changes
        return [
            _phase(GOTO, SELF, zs, Z_ABS, grip=OPEN),
            _phase(GOTO, SELF, zs, Z_ABS, grip=CLOSED),
            _phase(GOTO, BUTTON, zs, Z_ABS, grip=CLOSED),
            _phase(GOTO, BUTTON, 0.045, Z_ABS, grip=CLOSED),
            _phase(PRESS, BUTTON, -0.01, Z_ABS, grip=CLOSED, val=scene[S.LED]),
            _phase(GOTO, SELF, zs, Z_ABS, grip=CLOSED),
        ], -1

    # --- per step --------------------------------------------------------------------------------------
    def _refs(self, robot, scene):
        n = self.n
        lay = self.layout
        refs = np.zeros((n, 9, 3))
        refs[:, SELF] = robot[:, S.TCP]
        refs[:, BLOCK : BLOCK + 3] = blocks_view(scene)[..., :3]
        hxy = lay.handle_xy(scene[:, S.DRAWER])
        refs[:, HANDLE] = np.stack([hxy[:, 0], hxy[:, 1], np.full(n, S.HANDLE_Z)], -1)
        refs[:, KNOB] = np.stack([lay.lid_x(scene[:, S.SLIDER]), np.full(n, S.KNOB_Y), np.full(n, S.LID_Z + 0.015)], -1)
        refs[:, BUTTON] = np.stack([lay.button_xy[:, 0], lay.button_xy[:, 1], np.zeros(n)], -1)
        refs[:, SWITCH] = np.stack([lay.switch_knob_x(scene[:, S.SWITCH]), lay.switch_y, np.full(n, S.SWITCH_Z)], -1)
        refs[:, POINT] = self.point[np.arange(n), self.ptr]
        return refs

    def _targets(self, robot, scene, held_b):
        """Target tcp (N, 3), yaw (N,), gripper (N,) of the current phase, and its done / failed flags."""
        ar, ph = np.arange(self.n), self.ptr
        tcp, yaw, width = robot[:, S.TCP], robot[:, S.YAW], robot[:, S.WIDTH]
        kind = self.kind[ar, ph]
        refs = self._refs(robot, scene)
        ref = refs[ar, self.ref[ar, ph]]
        bpos = blocks_view(scene)[ar, np.maximum(self.block, 0), :3]
        xy = ref[:, :2] + self.ofs[ar, ph]
        xy = np.where(self.held_xy[ar, ph][:, None], tcp[:, :2] + xy - bpos[:, :2], xy)
        zmode, zp = self.zmode[ar, ph], self.z[ar, ph]
        z = np.where(zmode == Z_ABS, zp, np.where(zmode == Z_REL, ref[:, 2] + zp, tcp[:, 2] + zp - bpos[:, 2]))
        target = np.concatenate([xy, z[:, None]], -1)
        yaw_t = self.yaw[ar, ph]
        grip = self.grip[ar, ph]
        val = self.val[ar, ph]
        hold = (kind == RELEASE) | (kind == ROTATE) | (kind == DONE)
        target = np.where(hold[:, None], tcp, target)
        grip = np.where(kind == DONE, robot[:, S.GRIP_ACTION], grip)
        yaw_t = np.where(kind == DONE, yaw, yaw_t)

        # dragging a fixture: move the tcp by the remaining travel along the fixture's axis
        fix = self.fix[ar, ph]
        cur = np.select([fix == 0, fix == 1], [scene[:, S.DRAWER], scene[:, S.SLIDER]], scene[:, S.SWITCH])
        drag = kind == DRAG
        rem = val - cur
        target[:, 0] = np.where(drag & (fix > 0), tcp[:, 0] + rem, target[:, 0])
        target[:, 1] = np.where(drag & (fix == 0), tcp[:, 1] - rem, target[:, 1])
        # pushing: target x at the far side of the goal, y tracking the block
        push = kind == PUSH
        d = -np.sign(self.ofs[ar, ph, 0])
        press = kind == PRESS

        err = target - tcp
        yaw_err = wrap_angle(yaw_t - yaw)
        at = (np.hypot(err[:, 0], err[:, 1]) < XY_TOL) & (np.abs(err[:, 2]) < Z_TOL) & (np.abs(yaw_err) < YAW_TOL)
        settled = np.where(grip > 0, width > S.GRIP_MAX - 1e-3, (width < 1e-3) | held_b)
        done = np.select(
            [kind == GOTO, kind == GRASP, kind == CLOSE, kind == RELEASE, drag, push, kind == ROTATE, press],
            [
                at & settled,
                held_b,
                width < 1e-3,
                width > 0.075,
                np.abs(rem) < 0.004,
                (bpos[:, 0] - val) * d >= 0,
                np.abs(yaw_err) < 0.03,
                np.abs(scene[:, S.LED] - val) > 0.5,
            ],  # fmt: skip
            False,
        )
        in_zone = self._in_fixture_zone(robot, scene, fix)
        failed = np.select(
            [kind == GRASP, drag, push],
            [
                (width < 1e-3) & ~held_b,
                ~in_zone | (width > S.CLOSED_W),
                (np.abs(tcp[:, 1] - bpos[:, 1]) > 0.03) | ((bpos[:, 0] - tcp[:, 0]) * d < 0),
            ],  # fmt: skip
            False,
        )
        failed |= self.need[ar, ph] & ~held_b
        return target, yaw_t, grip, done, failed

    def _in_fixture_zone(self, robot, scene, fix):
        lay, tcp = self.layout, robot[:, S.TCP]
        hxy = lay.handle_xy(scene[:, S.DRAWER])
        zones = [
            (hxy[:, 0], hxy[:, 1], S.HANDLE_ZONE),
            (lay.lid_x(scene[:, S.SLIDER]), np.full(self.n, S.KNOB_Y), S.KNOB_ZONE),
            (lay.switch_knob_x(scene[:, S.SWITCH]), lay.switch_y, S.SWITCH_ZONE),
        ]
        ins = []
        for cx, cy, (hx, hy, z0, z1) in zones:
            ins.append(
                (np.abs(tcp[:, 0] - cx) < hx) & (np.abs(tcp[:, 1] - cy) < hy) & (tcp[:, 2] >= z0) & (tcp[:, 2] <= z1)
            )
        return np.select([fix == 0, fix == 1], ins[:2], ins[2])

    def act(self, state: Mapping[str, np.ndarray]) -> np.ndarray:
        """Actions (N, 7) float32 for the current states; advances each env's phase when its goal is met."""
        robot = np.asarray(state["robot_obs"], np.float64).reshape(self.n, -1)
        scene = np.asarray(state["scene_obs"], np.float64).reshape(self.n, -1)
        ar = np.arange(self.n)
        held = held_blocks(robot, scene)
        held_b = np.where(self.block >= 0, held[ar, np.maximum(self.block, 0)], False)
        _, _, _, done, failed = self._targets(robot, scene, held_b)
        retry = self.retry[ar, self.ptr]
        give_up = failed & ((retry < 0) | (self.retries >= MAX_RETRIES))
        self.retries += failed & ~give_up
        last = MAX_PHASES - 1
        self.ptr = np.where(
            give_up, last, np.where(failed, retry, np.where(done, np.minimum(self.ptr + 1, last), self.ptr))
        )
        self.failed |= give_up
        target, yaw_t, grip, _, _ = self._targets(robot, scene, held_b)
        speed = self.speed[:, None]
        a = np.zeros((self.n, 7))
        a[:, :3] = np.clip((target - robot[:, S.TCP]) * 50.0, -speed, speed)
        a[:, 5] = np.clip(wrap_angle(yaw_t - robot[:, S.YAW]) * 20.0, -speed[:, 0], speed[:, 0])
        if self.noise > 0:
            a[:, :6] += self.rng.normal(0.0, self.noise, (self.n, 6)) * np.array([1, 1, 1, 0, 0, 0.5])
        a[:, :6] = np.clip(a[:, :6], -1.0, 1.0)
        a[:, 6] = grip
        return a.astype(np.float32)


class ExpertController:
    """The scripted experts as a controller (K = 1): the benchmark's upper reference and the data recorder.

    `rng` (overrides `seed`) lets a caller share one generator with the rest of its sampling.
    """

    def __init__(self, scenes: Sequence[str], noise: float = 0.0, seed: int = 0,
                 rng: np.random.Generator | None = None, speed: tuple[float, float] = SPEED):  # fmt: skip
        rng = rng if rng is not None else np.random.default_rng(seed)
        self.expert = TabletopExpert(list(scenes), noise=noise, rng=rng, speed=speed)

    def begin(self, state: Mapping[str, np.ndarray], tasks: Sequence[str | None], mask: np.ndarray) -> None:
        self.expert.begin(state, tasks, mask)

    def act(self, obs: Mapping[str, np.ndarray], state: Mapping[str, np.ndarray], mask: np.ndarray) -> np.ndarray:
        return self.expert.act(state)[:, None, :]  # (N, 1, 7)
