"""Expert demonstrations recorded in real CALVIN, in CALVIN's on-disk layout (`vampo data generate --env calvin`).

Each episode is one chain of expert-supported tasks from one of CALVIN's evaluation start states (chains drawn by
`sequences.draw_chain`: every task valid in the symbolic state it starts from), executed by the scripted experts
in calvin_env through the evaluation's chain loop and judged by CALVIN's task checker; a chain stops at its first
failed subtask and the episode ends at the frame of its last success (an episode whose first subtask fails is
dropped and a new chain is drawn). Every frame has CALVIN's keys — rgb_static (200, 200, 3), rgb_gripper
(84, 84, 3), depth_static (200, 200), depth_gripper (84, 84), actions (absolute: the IK target the relative action
set, euler, gripper), rel_actions, robot_obs (15), scene_obs (24) — and each completed subtask one annotation from
its start frame to the frame the checker said done (`instructions.TRAIN_INSTRUCTIONS`). `vampo.data.record`'s
split folder also makes `--resume` and `--overwrite` work as for the other environments.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vampo.envs import protocol
from vampo.envs.protocol import GenerateSettings

FRAME_KEYS = ("rgb_static", "rgb_gripper", "depth_static", "depth_gripper", "robot_obs", "scene_obs")
MAX_REL_POS, MAX_REL_ORN = 0.02, 0.05  # calvin_env's robot: metres / radians of one full relative action


@dataclass
class CalvinGenerate(GenerateSettings):
    """`vampo data generate --env calvin`: scenes, how many chains, their length, expert noise, envs in parallel."""

    name: str = "calvin"
    scenes: list[str] = field(default_factory=lambda: ["D"])  # calvin_env scenes, round-robin over episodes
    split: str = "training"  # folder name under the output root
    episodes: int = 10  # chains to record
    chain_len: int = 5  # subtasks per chain (fewer when no valid chain of expert tasks is that long)
    tasks: list[str] = field(default_factory=lambda: ["experts"])  # tasks the chains draw from (names or groups)
    seed: int = 0  # fixes start states, chains, expert noise and paraphrases
    max_steps: int = 360  # per subtask, as in CALVIN's evaluation
    batch: int = 2  # chains executed together (worker processes)
    noise: float = 0.02  # expert action noise (std, in action units) so demonstrations vary
    use_egl: bool = False
    compress: bool = True  # np.savez_compressed per frame

    def validate(self) -> None:
        from vampo.envs.calvin.environment import TASK_GROUPS
        from vampo.envs.calvin.sequences import TASKS
        from vampo.envs.calvin.sim import SCENES

        bad = [s for s in self.scenes if s not in SCENES]
        if bad or not self.scenes:
            raise ValueError(f"scenes: unknown {bad} (calvin_env's scenes: {list(SCENES)})")
        for key in ("episodes", "chain_len", "batch", "max_steps"):
            if getattr(self, key) < 1:
                raise ValueError(f"{key} must be >= 1, got {getattr(self, key)}")
        if not self.noise >= 0:
            raise ValueError(f"noise must be >= 0, got {self.noise}")
        unknown = [t for t in self.tasks if t not in TASKS and t not in TASK_GROUPS]
        if unknown or not self.tasks:
            raise ValueError(f"tasks: unknown {unknown} (CALVIN tasks or one of {list(TASK_GROUPS)})")
        if not self.split or "/" in self.split:
            raise ValueError(f"split must be a folder name such as 'training', got {self.split!r}")


def draw_episodes(cfg: CalvinGenerate, b: int) -> list[tuple[str, dict[str, np.ndarray], tuple[str, ...]]]:
    """Batch b's (scene, start state, chain) triples; batch b uses the seed sequence (seed, b)."""
    from vampo.envs.calvin import experts
    from vampo.envs.calvin import sequences as seqs
    from vampo.envs.calvin.environment import resolve_tasks

    allowed = [t for t in resolve_tasks(cfg.tasks) if t in experts.SUPPORTED]
    if not allowed:
        raise ValueError(f"tasks {cfg.tasks}: none has a scripted expert (those that do: {list(experts.SUPPORTED)})")
    rng = np.random.default_rng([cfg.seed, b])
    conditions = seqs.initial_conditions()
    out = []
    while len(out) < cfg.batch:
        cond = conditions[int(rng.integers(len(conditions)))]
        chain = seqs.draw_chain(cond, cfg.chain_len, rng, allowed)
        if chain is None:
            continue
        robot, scene_obs = seqs.initial_state(cond)
        scene = cfg.scenes[(b * cfg.batch + len(out)) % len(cfg.scenes)]
        if scene != "D":  # CALVIN's start states are D's: blocks onto the scene's own surfaces
            from vampo.envs.calvin.sim import for_scene

            scene_obs = for_scene(scene_obs, scene)
        out.append((scene, {"robot_obs": robot, "scene_obs": scene_obs}, chain))
    return out


class _Recorder:
    """Chain-loop observer: every frame (with depth) and the relative and absolute action taken from it."""

    def __init__(self, env: Any) -> None:
        self.env = env
        self.obs: dict[str, list[np.ndarray]] = {}
        self.rel: list[np.ndarray] = []
        self.abs: list[np.ndarray] = []

    def __call__(self, obs: Mapping[str, np.ndarray], state: Mapping[str, Any], a: np.ndarray | None) -> None:
        frame = {**obs, **self.env.depth()}
        frame["robot_obs"], frame["scene_obs"] = state["robot_obs"], state["scene_obs"]
        for key in FRAME_KEYS:
            self.obs.setdefault(key, []).append(np.asarray(frame[key]))
        n = state["robot_obs"].shape[0]
        if a is None:  # the final frame: a zero-motion action that keeps the gripper as it is
            a = np.zeros((n, protocol.ACTION_DIM))
            a[:, 6] = np.where(state["robot_obs"][:, 14] > 0, protocol.GRIPPER_OPEN, protocol.GRIPPER_CLOSE)
        rel = protocol.clip_action(np.asarray(a, dtype=np.float64)).astype(np.float64)
        self.rel.append(rel)
        self.abs.append(absolute_actions(state, rel))

    def episode(self, i: int, end: int) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        frames = {key: np.stack([f[i] for f in v[: end + 1]]) for key, v in self.obs.items()}
        rel = np.stack([r[i] for r in self.rel[: end + 1]])
        ab = np.stack([r[i] for r in self.abs[: end + 1]])
        rel[end, :6] = 0.0  # the episode's last frame: stand still
        ab[end, :6] = ab[end - 1, :6] if end > 0 else ab[end, :6]
        return frames, rel, ab


def absolute_actions(state: Mapping[str, Any], rel: np.ndarray) -> np.ndarray:
    """CALVIN's absolute action: the IK target after the relative action (position, euler), gripper (N, 7)."""
    out = np.empty((rel.shape[0], 7))
    for i in range(rel.shape[0]):
        sim = state["sim"][i] if "sim" in state else None
        pos = np.asarray(sim["target_pos"]) if sim is not None else state["robot_obs"][i, :3]
        orn = np.asarray(sim["target_orn"]) if sim is not None else state["robot_obs"][i, 3:6]
        out[i, :3] = pos + rel[i, :3] * MAX_REL_POS
        out[i, 3:6] = orn + rel[i, 3:6] * MAX_REL_ORN
        out[i, 6] = rel[i, 6]
    return out


def write_env_config(split_dir: Path, scene: str, use_egl: bool) -> None:
    """`<split>/.hydra/merged_config.yaml` as CALVIN's datasets carry it: the env config the frames were recorded
    with (so `env.dataset_path` can point at the generated data, as at CALVIN's own)."""
    from omegaconf import OmegaConf

    from vampo.envs.calvin.sim import scene_config

    cfg = scene_config(scene, use_egl)
    keep = OmegaConf.create({k: cfg[k] for k in ("cameras", "env", "scene", "robot", "data_path", "use_vr", "seed")
                             if k in cfg})  # fmt: skip
    (split_dir / ".hydra").mkdir(parents=True, exist_ok=True)
    OmegaConf.save(keep, split_dir / ".hydra" / "merged_config.yaml", resolve=True)


def generate_split(out: str | Path, cfg: CalvinGenerate, encoder: Any = None, progress: bool = True,
                   overwrite: bool = False, resume: bool = False, vec_env: Any = None) -> dict[str, Any]:  # fmt: skip
    """Write `cfg.episodes` expert episodes to `out/cfg.split`; returns the split's `vampo data check` summary."""
    from tqdm import tqdm

    from vampo.data.check import check_split
    from vampo.data.record import open_split
    from vampo.envs.calvin.adapter import make_calvin_env
    from vampo.envs.calvin.experts import CalvinExpertController
    from vampo.envs.calvin.instructions import sample_instruction
    from vampo.envs.calvin.sim import import_calvin_env
    from vampo.envs.chains import run_chains

    cfg.validate()
    if vec_env is None:
        import_calvin_env()  # before the split folder exists: a missing simulator leaves nothing behind
    split_dir, writer, run, done_batches, encoder = open_split(out, cfg, encoder, overwrite, resume)
    if vec_env is None:
        write_env_config(split_dir, cfg.scenes[0], cfg.use_egl)
    envs: dict[str, Any] = {}
    with run:
        try:
            n_done = len(writer.episodes)
            bar = tqdm(total=cfg.episodes, initial=n_done, desc=f"generate {cfg.split}", unit="ep",
                       disable=not progress)  # fmt: skip
            b = done_batches
            while n_done < cfg.episodes:
                episodes = draw_episodes(cfg, b)
                rng = np.random.default_rng([cfg.seed, b, 1])
                completed = []
                for scene in sorted({s for s, _, _ in episodes}):
                    part = [e for e in episodes if e[0] == scene]
                    if scene not in envs:
                        envs[scene] = vec_env if vec_env is not None else make_calvin_env(
                            None, cfg.batch, scene=scene, use_egl=cfg.use_egl, cameras_on=True, depth=True)
                    env = envs[scene] if len(part) == envs[scene].num_envs else envs[scene].subset(len(part))
                    geometry = [e.geometry() if hasattr(e, "geometry") else {} for e in env.envs]
                    ctrl = CalvinExpertController(geometry, noise=cfg.noise, seed=int(rng.integers(2**31)))
                    rec = _Recorder(env)
                    res = run_chains(ctrl, part, env, cfg.max_steps, progress=False, observer=rec)
                    for i, r in enumerate(res.chains):
                        if n_done >= cfg.episodes or r.completed == 0:
                            continue
                        done_at = np.cumsum(r.steps[: r.completed]).tolist()
                        frames, rel, ab = rec.episode(i, done_at[-1])
                        anns, a = [], 0
                        for k in range(r.completed):
                            anns.append((a, done_at[k], sample_instruction(r.chain[k], rng), r.chain[k]))
                            a = done_at[k]
                        frames["robot_obs"] = frames["robot_obs"].astype(np.float64)
                        frames["scene_obs"] = frames["scene_obs"].astype(np.float64)
                        frames["rel_actions"], frames["actions"] = rel, ab
                        writer.add_episode(frames, anns, scene)
                        completed.append(r.completed)
                        n_done += 1
                        bar.update(1)
                writer.flush(encoder)
                run.log(b, episodes=n_done, batch_episodes=len(completed),
                        avg_len=float(np.mean(completed)) if completed else 0.0, chain_len=cfg.chain_len)  # fmt: skip
                b += 1
            bar.close()
            run.finish()
        finally:
            if vec_env is None:
                for env in envs.values():
                    env.close()
    return check_split(split_dir, every=1)
