"""`vampo data generate`: expert demonstrations in CALVIN's layout, on the tabletop or on MetaWorld.

Tabletop: each episode is one chain executed by the scripted experts (a chain stops at its first failed subtask;
the episode then ends at the last success) and carries one language annotation per completed subtask, covering
the frames from the subtask's start to the frame at which the oracle judged it done.
MetaWorld (`generate_metaworld_split`): each episode is one task run by MetaWorld's scripted policy until its
`info["success"]`, with one annotation (the task's sentence) covering the whole episode; failed runs are dropped.
Episodes are generated in batches (all envs of a batch stepped together); batch b uses the seed sequence
(seed, b), so a resumed run writes the same data as an uninterrupted one.
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vampo.data.calvin import CalvinWriter
from vampo.envs.metaworld.tasks import MT10, resolve_tasks
from vampo.envs.tabletop.chains import sample_chain
from vampo.envs.tabletop.instructions import sample_instruction
from vampo.envs.tabletop.rollout import run_expert_chains
from vampo.envs.tabletop.scene import SCENES, sample_start_state

log = logging.getLogger(__name__)

SPLITS = ("training", "validation")


@dataclass
class GenerateConfig:
    scenes: list[str] = field(default_factory=lambda: ["A", "B", "C"])  # ABC→D: train on A, B, C
    split: str = "training"  # folder name under the output root
    episodes: int = 32  # chains to record (episodes whose first subtask fails are redrawn)
    chain_len: int = 5  # subtasks per chain (CALVIN 5, L-CALVIN 10)
    seed: int = 0  # fixes start states, chains, expert noise and paraphrases
    image_size: int = 64  # static camera (CALVIN: 200)
    gripper_size: int = 32  # gripper camera (CALVIN: 84)
    max_steps: int = 360  # per subtask, as in CALVIN's evaluation
    batch: int = 16  # chains executed together
    noise: float = 0.1  # expert action noise (std, in action units) so demonstrations vary
    paraphrases: str = "train"  # instruction set for the annotations: "train" or "eval"
    compress: bool = True  # np.savez_compressed per frame

    def validate(self) -> None:
        bad = [s for s in self.scenes if s not in SCENES]
        if bad or not self.scenes:
            raise ValueError(f"scenes: unknown {bad} (known: {sorted(SCENES)})")
        if self.episodes < 1 or self.chain_len < 1 or self.batch < 1 or self.max_steps < 1:
            raise ValueError("episodes, chain_len, batch and max_steps must be >= 1")
        if self.paraphrases not in ("train", "eval"):
            raise ValueError(f"paraphrases must be 'train' or 'eval', got {self.paraphrases!r}")
        if not self.split or "/" in self.split:
            raise ValueError(f"split must be a folder name such as 'training', got {self.split!r}")


def _scene_seq(cfg: GenerateConfig, b: int) -> list[str]:
    return [cfg.scenes[(b * cfg.batch + i) % len(cfg.scenes)] for i in range(cfg.batch)]


def _open_split(out: str | Path, cfg: Any, encoder: Any, overwrite: bool, resume: bool) -> tuple:
    """(split_dir, writer, runlog, finished batches, encoder) for a new, overwritten or resumed split folder."""
    import yaml

    from vampo.config import config_to_dict, save_config
    from vampo.runlog import RunLog, read_metrics

    split_dir = Path(out) / cfg.split
    if encoder is None:
        from vampo.data.text import SentenceEncoder

        encoder = SentenceEncoder()
    done_batches = 0
    if split_dir.exists() and any(split_dir.iterdir()):
        if resume and (split_dir / "generation_state.json").is_file() and (split_dir / "metrics.jsonl").is_file():
            old = (split_dir / "config.yaml").read_text() if (split_dir / "config.yaml").is_file() else None
            if old is not None and yaml.safe_load(old) != config_to_dict(cfg):
                raise ValueError(f"{split_dir}/config.yaml: --resume with a different config; use --overwrite")
            done_batches = len(read_metrics(split_dir / "metrics.jsonl"))
        elif overwrite:
            shutil.rmtree(split_dir)
        else:
            raise ValueError(f"{split_dir} exists and is not empty (use --overwrite, or --resume an interrupted run)")
    writer = CalvinWriter.resume(split_dir, cfg.compress) if done_batches else CalvinWriter(split_dir, cfg.compress)
    runlog = RunLog(split_dir, cfg if not done_batches else None)
    if done_batches:
        runlog.truncate_after(done_batches - 1)
    if not done_batches:
        save_config(cfg, split_dir / "config.yaml")
    return split_dir, writer, runlog, done_batches, encoder


def generate_split(out: str | Path, cfg: GenerateConfig, encoder=None, progress: bool = True,
                   overwrite: bool = False, resume: bool = False) -> dict[str, Any]:  # fmt: skip
    """Write `cfg.episodes` expert episodes to `out/cfg.split`; returns a summary dict."""
    from tqdm import tqdm

    cfg.validate()
    split_dir, writer, runlog, done_batches, encoder = _open_split(out, cfg, encoder, overwrite, resume)
    n_done = len(writer.episodes)
    bar = tqdm(total=cfg.episodes, initial=n_done, desc=f"generate {cfg.split}", unit="ep", disable=not progress)
    b = done_batches
    while n_done < cfg.episodes:
        rng = np.random.default_rng([cfg.seed, b])
        scenes = _scene_seq(cfg, b)
        starts, chains = [], []
        for sc in scenes:
            chain = None
            while chain is None:
                st = sample_start_state(sc, rng)
                chain = sample_chain(st, sc, cfg.chain_len, rng)
            starts.append(st)
            chains.append(chain)
        results = run_expert_chains(scenes, starts, chains, rng, max_steps=cfg.max_steps, noise=cfg.noise, record=True,
                                    image_size=cfg.image_size, gripper_size=cfg.gripper_size, depth=True)  # fmt: skip
        completed = []
        for r in results:
            if n_done >= cfg.episodes or r.completed == 0:
                continue
            anns, a = [], 0
            for k in range(r.completed):
                end = r.success_frames[k]
                anns.append((a, end, sample_instruction(r.chain[k], rng, cfg.paraphrases), r.chain[k]))
                a = end
            frames = {key: r.frames[key] for key in ("rgb_static", "rgb_gripper", "depth_static", "depth_gripper")}
            frames["robot_obs"] = r.frames["robot_obs"].astype(np.float64)
            frames["scene_obs"] = r.frames["scene_obs"].astype(np.float64)
            frames["rel_actions"], frames["actions"] = r.rel_actions, r.actions
            writer.add_episode(frames, anns, r.scene)
            completed.append(r.completed)
            n_done += 1
            bar.update(1)
        writer.flush(encoder)
        runlog.log(b, episodes=n_done, batch_episodes=len(completed),
                   avg_len=float(np.mean([r.completed for r in results])), chain_len=cfg.chain_len)  # fmt: skip
        b += 1
    bar.close()
    runlog.close()
    from vampo.data.check import check_split

    return check_split(split_dir, every=max(1, 10))


@dataclass
class MetaWorldGenerateConfig:
    tasks: list[str] = field(default_factory=lambda: list(MT10))  # task names (resolve "mt10"/"mt50" first)
    split: str = "training"  # folder name under the output root
    episodes: int = 20  # successful episodes in all, spread round-robin over the tasks
    seed: int = 0  # fixes the layouts (episode seeds) and the expert noise
    image_size: int = 64  # static camera (CALVIN: 200)
    gripper_size: int = 32  # wrist camera (CALVIN: 84)
    max_steps: int = 500  # MetaWorld's horizon; runs without success within it are dropped
    batch: int = 10  # episodes executed together (one env each, stepped in lockstep)
    noise: float = 0.1  # expert xyz noise (std, MetaWorld action units) so demonstrations vary
    static_camera: str = "corner"  # rendered upright (MuJoCo renders this camera upside down)
    gripper_camera: str = "gripperPOV"  # the wrist camera
    compress: bool = True  # np.savez_compressed per frame

    def validate(self) -> None:
        self.tasks = resolve_tasks(self.tasks)
        if self.episodes < 1 or self.batch < 1 or self.max_steps < 1:
            raise ValueError("episodes, batch and max_steps must be >= 1")
        if self.noise < 0:
            raise ValueError(f"noise must be >= 0, got {self.noise}")
        if not self.split or "/" in self.split:
            raise ValueError(f"split must be a folder name such as 'training', got {self.split!r}")


def generate_metaworld_split(out: str | Path, cfg: MetaWorldGenerateConfig, encoder=None, progress: bool = True,
                             overwrite: bool = False, resume: bool = False) -> dict[str, Any]:  # fmt: skip
    """Write `cfg.episodes` successful MetaWorld expert episodes to `out/cfg.split`; returns the check summary.

    Batch b runs slot i on task `tasks[(b·batch + i) mod T]` with the seed drawn from (seed, b, i); the recorded
    `rel_actions` are the executed expert actions in our 7-D format, `actions` their absolute targets."""
    from tqdm import tqdm

    from vampo.envs.metaworld.env import MetaWorldVecEnv
    from vampo.envs.metaworld.rollout import ExpertController, run_episodes
    from vampo.envs.metaworld.tasks import instruction

    cfg.validate()
    split_dir, writer, runlog, done_batches, encoder = _open_split(out, cfg, encoder, overwrite, resume)
    n_done = len(writer.episodes)
    bar = tqdm(total=cfg.episodes, initial=n_done, desc=f"generate {cfg.split}", unit="ep", disable=not progress)
    n_tasks = len(cfg.tasks)
    slot_tasks = lambda b: [cfg.tasks[(b * cfg.batch + i) % n_tasks] for i in range(cfg.batch)]
    env = MetaWorldVecEnv(slot_tasks(done_batches), cfg.image_size, cfg.gripper_size, depth=True, images=True,
                          static_camera=cfg.static_camera, gripper_camera=cfg.gripper_camera,
                          max_path_length=cfg.max_steps)  # fmt: skip
    b = done_batches
    try:
        while n_done < cfg.episodes:
            ss_layout, ss_noise = np.random.SeedSequence([cfg.seed, b]).spawn(2)
            seeds = ss_layout.generate_state(cfg.batch).tolist()
            ctrl = ExpertController(cfg.batch, noise=cfg.noise, seed=int(ss_noise.generate_state(1)[0]))
            m = min(cfg.batch, cfg.episodes - n_done)  # the last batch runs only the slots still needed
            eps = run_episodes(env, ctrl, slot_tasks(b)[:m], seeds[:m], max_steps=cfg.max_steps, record=True)
            kept = 0
            for ep in eps:
                if n_done >= cfg.episodes or not ep.success:
                    continue
                frames = {k: ep.frames[k] for k in ("rgb_static", "rgb_gripper", "depth_static", "depth_gripper")}
                frames["robot_obs"] = ep.frames["robot_obs"].astype(np.float64)
                frames["scene_obs"] = ep.frames["scene_obs"].astype(np.float64)
                frames["rel_actions"], frames["actions"] = ep.rel_actions, ep.actions
                t = len(ep.rel_actions)
                writer.add_episode(frames, [(0, t - 1, instruction(ep.task), ep.task)], "metaworld")
                n_done += 1
                kept += 1
                bar.update(1)
            writer.flush(encoder)
            runlog.log(b, episodes=n_done, batch_episodes=kept, success_rate=float(np.mean([e.success for e in eps])),
                       mean_steps=float(np.mean([e.steps for e in eps])))  # fmt: skip
            b += 1
    finally:
        env.close()
        bar.close()
        runlog.close()
    from vampo.data.check import check_split

    return check_split(split_dir, every=max(1, 10))
