"""Privileged-state tools for the tabletop's diagnostics (experiments/): what a vision policy has to infer.

Fixture coordinates of each scene variant, the scene of each recorded annotation, state → action windows of a
recorded split, success tallies per task category, how far a controller got towards holding a fixture, and expert
futures re-run from a recorded state.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from vampo.envs.tabletop import scene as S
from vampo.envs.tabletop.scene import SCENES, LayoutBatch
from vampo.envs.tabletop.tasks import CATEGORY_OF, TASK_INDEX, TASKS


def layout_features(scene: str) -> np.ndarray:
    """(10,) where a scene variant put its fixtures: cabinet x, drawer x, button, LED, switch x0 and y, bulb (x, y)."""
    lay = SCENES[scene]
    return np.array([lay.cabinet_x, lay.drawer_x, *lay.button_xy, *lay.led_xy, lay.switch_x0, lay.switch_y,
                     *lay.bulb_xy], np.float32)  # fmt: skip


def annotation_scenes(split: str | Path, starts: np.ndarray) -> list[str]:
    """The scene variant of the episode holding each annotation start frame (from `vampo data generate`'s
    generation_state.json: its scene_info.npy, like CALVIN's, keeps only one frame range per scene)."""
    path = Path(split) / "generation_state.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: needed for each episode's scene variant (a split from `vampo data generate`)")
    st = json.loads(path.read_text())
    eps, scenes = np.asarray(st["episodes"]), st["scenes"]  # (E, 2) first/last frame, (E,)
    k = np.searchsorted(eps[:, 0], starts, side="right") - 1
    if (k < 0).any() or (starts > eps[np.maximum(k, 0), 1]).any():
        raise ValueError(f"{path}: an annotation starts outside every episode")
    return [scenes[i] for i in k]


def state_windows(split: str | Path, chunk: int, layout: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(X (N, 15 + 24 + 33 [+ 10]), Y (N, chunk·7), annotation index (N,), annotations) from a CALVIN-layout split.

    Every frame of every annotated subtask is one window; its chunk repeats the subtask's last action at the end.
    """
    from vampo.data.calvin import load_annotations, load_frame

    ann = load_annotations(split)
    scenes = annotation_scenes(split, np.asarray(ann["indx"])[:, 0]) if layout else None
    X, Y, A = [], [], []
    for j, ((s, e), task) in enumerate(zip(ann["indx"], ann["task"], strict=True)):
        if task not in TASK_INDEX:
            raise ValueError(f"{split}: annotation {j} has task {task!r}, not a tabletop task")
        fr = [load_frame(split, f, ("robot_obs", "scene_obs", "rel_actions")) for f in range(s, e + 1)]
        robot = np.stack([f["robot_obs"] for f in fr])  # (T, 15)
        scene = np.stack([f["scene_obs"] for f in fr])  # (T, 24)
        act = np.stack([f["rel_actions"] for f in fr])  # (T, 7)
        onehot = np.zeros((len(fr), len(TASKS)), np.float32)
        onehot[:, TASK_INDEX[task]] = 1
        idx = np.minimum(np.arange(len(fr))[:, None] + np.arange(chunk)[None], len(fr) - 1)  # (T, K)
        parts = [robot, scene, onehot]
        if scenes is not None:
            parts.append(np.broadcast_to(layout_features(scenes[j]), (len(fr), 10)))
        X.append(np.concatenate(parts, 1))
        Y.append(act[idx].reshape(len(fr), -1))  # (T, K·7)
        A.append(np.full(len(fr), j))
    return np.concatenate(X, dtype=np.float32), np.concatenate(Y, dtype=np.float32), np.concatenate(A), len(ann["task"])


def success_by_category(seqs: list[tuple], completed: list[int]) -> tuple[float, dict[str, float]]:
    """(success rate, rate per task category) of one-subtask episodes `seqs` (scene, start, (task,))."""
    cat: dict[str, list[int]] = defaultdict(list)
    for (_, _, chain), d in zip(seqs, completed, strict=True):
        cat[CATEGORY_OF[chain[0]]].append(d)
    return round(float(np.mean(completed)), 3), {c: round(float(np.mean(v)), 3) for c, v in sorted(cat.items())}


# The fixtures a closed gripper drags (physics.step): category → its scene_obs index and the grasp zone
# (|dx|, |dy|, z range) around its handle in which the fixture follows the tcp.
GRASPED = {
    "drawer": (S.DRAWER, S.HANDLE_ZONE),
    "slider": (S.SLIDER, S.KNOB_ZONE),
    "lightbulb": (S.SWITCH, S.SWITCH_ZONE),
}
FUNNEL = ("zone_xy", "zone", "held", "moved")


def grasp_point(category: str, scene_obs: np.ndarray, layout: LayoutBatch) -> np.ndarray:
    """(N, 2) x, y of the handle a closed gripper must hold to drag fixture `category`, for scene_obs (N, 24)."""
    if category == "drawer":
        return layout.handle_xy(scene_obs[:, S.DRAWER])
    if category == "slider":
        return np.stack([layout.lid_x(scene_obs[:, S.SLIDER]), np.full(len(scene_obs), S.KNOB_Y)], -1)
    if category == "lightbulb":
        return np.stack([layout.switch_knob_x(scene_obs[:, S.SWITCH]), layout.switch_y], -1)
    raise ValueError(f"no grasped fixture for task category {category!r} (known: {sorted(GRASPED)})")


def fixture_funnel(
    tasks: list[str], robot: np.ndarray, scene: np.ndarray, layout: LayoutBatch
) -> dict[str, np.ndarray]:
    """Per env, whether the tcp ever came within the grasp zone of its task's fixture in x, y (`zone_xy`) and in
    x, y, z (`zone`), held it there closed as physics.step requires (`held`), and moved it by > 1 cm (`moved`);
    robot (T, N, 15), scene (T, N, 24) recorded states, one grasped-fixture task per env (GRASPED)."""
    n = len(tasks)
    out = {k: np.zeros(n, bool) for k in FUNNEL}
    cat = [CATEGORY_OF[t] for t in tasks]
    for c in sorted(set(cat)):
        j = np.array([i for i in range(n) if cat[i] == c])
        if c not in GRASPED:
            raise ValueError(f"task category {c!r} has no grasped fixture (known: {sorted(GRASPED)})")
        fix, (hx, hy, z0, z1) = GRASPED[c]
        lay = layout.subset(j)
        tcp, sc = robot[:, j, :3], scene[:, j]
        hxy = np.stack([grasp_point(c, sc[t], lay) for t in range(len(sc))])  # (T, n_c, 2)
        xy = (np.abs(tcp[..., 0] - hxy[..., 0]) < hx) & (np.abs(tcp[..., 1] - hxy[..., 1]) < hy)
        zone = xy & (tcp[..., 2] >= z0) & (tcp[..., 2] <= z1)
        closed = (robot[:, j, S.WIDTH] < S.CLOSED_W) & (robot[:, j, S.GRIP_ACTION] < 0)  # closed, and told to stay
        held = zone[:-1] & closed[:-1] & (robot[1:, j, S.GRIP_ACTION] < 0)
        out["zone_xy"][j], out["zone"][j], out["held"][j] = xy.any(0), zone.any(0), held.any(0)
        out["moved"][j] = np.abs(sc[:, :, fix] - sc[:1, :, fix]).max(0) > 0.01
    return out


def expert_futures(split: str | Path, starts: list[int], tasks: list[str], num_frames: int, stride: int,
                   samples: int, noise: float, seed: int, replay: bool = False) -> np.ndarray:  # fmt: skip
    """(N, S, F, H, W, 3) uint8 static-camera clips: S expert rollouts (or, with `replay`, the recorded actions
    once) from the recorded state at each start frame, a frame every `stride` steps."""
    from vampo.data.calvin import load_frame
    from vampo.envs.tabletop.env import TabletopVecEnv
    from vampo.envs.tabletop.experts import TabletopExpert

    samples = 1 if replay else samples
    rec = [load_frame(split, t, ["robot_obs", "scene_obs", "rgb_static", "rgb_gripper"]) for t in starts]
    scenes = [s for s in annotation_scenes(split, np.asarray(starts)) for _ in range(samples)]
    n, horizon = len(scenes), (num_frames - 1) * stride
    state = {k: np.repeat(np.stack([r[k] for r in rec]), samples, 0) for k in ("robot_obs", "scene_obs")}
    env = TabletopVecEnv(n, scenes, rec[0]["rgb_static"].shape[0], rec[0]["rgb_gripper"].shape[0])
    obs = env.reset(states=state)
    if replay:  # (T, N, 7): the recorded relative actions of frames t .. t + horizon − 1
        actions = np.stack([[load_frame(split, t + k, ["rel_actions"])["rel_actions"] for t in starts]
                            for k in range(horizon)])  # fmt: skip
    else:
        expert = TabletopExpert(scenes, noise=noise, rng=np.random.default_rng(seed))
        expert.begin(env.get_state(), [t for t in tasks for _ in range(samples)])
    clip = [obs["rgb_static"]]
    for k in range(horizon):
        obs = env.step(actions[k] if replay else expert.act(env.get_state()))
        if (k + 1) % stride == 0:
            clip.append(obs["rgb_static"])
    frames = np.stack(clip, 1)  # (N·S, F, H, W, 3)
    return frames.reshape(len(starts), samples, *frames.shape[1:])
