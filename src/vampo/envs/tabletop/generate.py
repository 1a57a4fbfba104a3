"""Tabletop demonstrations in CALVIN's layout (`vampo data generate --env tabletop`).

Each episode is one chain executed by the scripted experts (a chain stops at its first failed subtask; the episode
then ends at the last success) and carries one language annotation per completed subtask, covering the frames from
the subtask's start to the frame at which the oracle judged it done. Episodes are generated in batches (all envs of
a batch stepped together); batch b uses the seed sequence (seed, b), so a resumed run writes the same data as an
uninterrupted one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vampo.envs.protocol import GenerateSettings
from vampo.envs.tabletop.chains import sample_chain
from vampo.envs.tabletop.experts import SPEED
from vampo.envs.tabletop.instructions import sample_instruction
from vampo.envs.tabletop.rollout import run_expert_chains
from vampo.envs.tabletop.scene import SCENES, sample_start_state
from vampo.envs.tabletop.tasks import SUITES


@dataclass
class TabletopGenerate(GenerateSettings):
    """`vampo data generate --env tabletop`: which scenes, how many chains, camera sizes, expert noise."""

    name: str = "tabletop"
    scenes: list[str] = field(default_factory=lambda: ["A", "B", "C"])  # ABC→D: train on A, B, C
    split: str = "training"  # folder name under the output root
    episodes: int = 32  # chains to record (episodes whose first subtask fails are redrawn)
    chain_len: int = 5  # subtasks per chain (CALVIN 5, L-CALVIN 10)
    suite: str = "all"  # the tasks chains draw from: "all" (CALVIN's) or "fixtures" (the demo suite)
    seed: int = 0  # fixes start states, chains, expert noise and paraphrases
    image_size: int = 64  # static camera (CALVIN: 200)
    gripper_size: int = 32  # gripper camera (CALVIN: 84)
    max_steps: int = 360  # per subtask, as in CALVIN's evaluation
    batch: int = 16  # chains executed together
    noise: float = 0.1  # expert action noise (std, in action units) so demonstrations vary
    # Range of the experts' per-subtask speed limit; [1, 1] makes them Markovian (the action a function of the
    # observed state, up to the noise), which the demo suite's data uses.
    expert_speed: list[float] = field(default_factory=lambda: list(SPEED))
    paraphrases: str = "train"  # instruction set for the annotations: "train" or "eval"
    compress: bool = True  # np.savez_compressed per frame

    def validate(self) -> None:
        bad = [s for s in self.scenes if s not in SCENES]
        if bad or not self.scenes:
            raise ValueError(f"scenes: unknown {bad} (known: {sorted(SCENES)})")
        for key in ("episodes", "chain_len", "batch", "max_steps", "image_size", "gripper_size"):
            if getattr(self, key) < 1:
                raise ValueError(f"{key} must be >= 1, got {getattr(self, key)}")
        if self.suite not in SUITES:
            raise ValueError(f"suite: unknown {self.suite!r} (known: {sorted(SUITES)})")
        lo_hi = self.expert_speed
        if len(lo_hi) != 2 or not 0 < lo_hi[0] <= lo_hi[1] <= 1:
            raise ValueError(f"expert_speed must be [lo, hi] with 0 < lo <= hi <= 1, got {lo_hi}")
        if not self.noise >= 0:
            raise ValueError(f"noise must be >= 0, got {self.noise}")
        if self.paraphrases not in ("train", "eval"):
            raise ValueError(f"paraphrases must be 'train' or 'eval', got {self.paraphrases!r}")
        if not self.split or "/" in self.split:
            raise ValueError(f"split must be a folder name such as 'training', got {self.split!r}")


def _scene_seq(cfg: TabletopGenerate, b: int) -> list[str]:
    return [cfg.scenes[(b * cfg.batch + i) % len(cfg.scenes)] for i in range(cfg.batch)]


def generate_split(out: str | Path, cfg: TabletopGenerate, encoder: Any = None, progress: bool = True,
                   overwrite: bool = False, resume: bool = False) -> dict[str, Any]:  # fmt: skip
    """Write `cfg.episodes` expert episodes to `out/cfg.split`; returns the split's `vampo data check` summary."""
    from tqdm import tqdm

    from vampo.data.check import check_split
    from vampo.data.record import open_split

    cfg.validate()
    split_dir, writer, run, done_batches, encoder = open_split(out, cfg, encoder, overwrite, resume)
    with run:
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
                    chain = sample_chain(st, sc, cfg.chain_len, rng, suite=cfg.suite)
                starts.append(st)
                chains.append(chain)
            results = run_expert_chains(scenes, starts, chains, rng, max_steps=cfg.max_steps, noise=cfg.noise,
                                        record=True, image_size=cfg.image_size, gripper_size=cfg.gripper_size,
                                        depth=True, speed=tuple(cfg.expert_speed))  # fmt: skip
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
            run.log(b, episodes=n_done, batch_episodes=len(completed),
                    avg_len=float(np.mean([r.completed for r in results])), chain_len=cfg.chain_len)  # fmt: skip
            b += 1
        bar.close()
        run.finish()
    return check_split(split_dir, every=max(1, 10))
