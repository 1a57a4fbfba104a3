"""The built-in tabletop as a plug-in: its evaluation (CALVIN's chain protocol), experts, data and start states."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from vampo.envs.chains import ChainTally, run_chains
from vampo.envs.parallel import map_batches, worker_slot
from vampo.envs.protocol import EvalOutcome, EvalSettings, PolicyFactory, RandomController
from vampo.envs.tabletop.experts import ExpertController
from vampo.envs.tabletop.generate import TabletopGenerate, generate_split
from vampo.envs.tabletop.instructions import eval_instruction
from vampo.envs.tabletop.scene import SCENES
from vampo.envs.tabletop.tasks import SUITES


@dataclass
class TabletopEval(EvalSettings):
    """Evaluation on the tabletop by CALVIN's protocol: chains of subtasks, a chain stops at its first failure."""

    name: str = "tabletop"
    # CALVIN uses 1000 chains; 100 keeps a CPU run to minutes (the CI is reported with the numbers).
    num_chains: int = 100
    # 5 for CALVIN, 10 for L-CALVIN.
    chain_len: int = 5
    # ABC→D: evaluate on the scene variant not seen in training (the demo suite: on the scenes it was trained on).
    scenes: list[str] = field(default_factory=lambda: ["D"])
    # The tasks chains draw from: "all" (CALVIN's) or "fixtures" (the demo suite; `vampo.envs.tabletop.tasks.SUITES`).
    suite: str = "all"
    # Fixes the list of chains, as CALVIN's fixed evaluation sequences.
    seed: int = 0
    # CALVIN's per-subtask step budget.
    max_steps: int = 360
    # Chains stepped together in one vectorised env (with `hold`, one batched policy call per chunk).
    batch: int = 100
    # Batches evaluated at once, each in a forked worker process with torch threads // workers threads (CPU
    # policies only); 0: one per torch thread on CPU, 1 on a GPU. On 2 cores two 1-thread workers ran 1.5× the
    # chains per second of one 2-thread process (docs/design.md §12). Each chain draws its policy noise from a
    # generator of its own, so a chain's result depends on neither `batch` nor `workers` at equal thread counts (the
    # floats differ in the last bits between thread counts, and the closed loop amplifies them: docs/design.md §12).
    workers: int = 1
    # A learned policy's chain whose chunk ran out waits, unstepped, until every chain of its batch has, so the
    # policy is asked for all of their chunks at once (one full call per chunk instead of a small one every step).
    # A waiting chain spends no step of its budget and sees nothing change, so the chains are the same
    # (docs/design.md §12); false: each re-plans at the step its chunk runs out (before 2026-12-24).
    hold: bool = True
    # Frame sizes of the env cameras (the tiny policy's VAE resizes to its own input size).
    image_size: int = 64
    gripper_size: int = 32
    # Which paraphrase a policy is told: "eval" (CALVIN's protocol: a sentence never seen in training) or "train"
    # (a diagnostic: does the policy fail on unseen sentences, or on the task itself?).
    paraphrases: str = "eval"

    def validate(self) -> None:
        for key in ("num_chains", "chain_len", "max_steps", "batch", "image_size", "gripper_size"):
            if getattr(self, key) < 1:
                raise ValueError(f"env.{key} must be >= 1, got {getattr(self, key)}")
        if self.workers < 0:
            raise ValueError(f"env.workers must be >= 0 (0: one per torch thread on CPU), got {self.workers}")
        bad = [s for s in self.scenes if s not in SCENES]
        if bad or not self.scenes:
            raise ValueError(f"env.scenes: unknown {bad} (known: {sorted(SCENES)})")
        if self.suite not in SUITES:
            raise ValueError(f"env.suite: unknown {self.suite!r} (known: {sorted(SUITES)})")
        if self.paraphrases not in ("train", "eval"):
            raise ValueError(f"env.paraphrases must be 'train' or 'eval', got {self.paraphrases!r}")


class Tabletop:
    """The tabletop plug-in (see `vampo.envs.protocol.Environment`)."""

    name = "tabletop"
    eval_settings = TabletopEval
    generate_settings = TabletopGenerate

    def evaluate(self, settings: TabletopEval, policy: str | PolicyFactory, seed: int, record: int = 0,
                 progress: bool = True) -> EvalOutcome:  # fmt: skip
        """`settings.num_chains` chains in batches of `settings.batch`, each batch one vectorised env."""
        from vampo.envs.tabletop.chains import eval_sequences
        from vampo.envs.tabletop.env import TabletopVecEnv

        settings.validate()
        seqs = eval_sequences(settings.num_chains, settings.chain_len, settings.scenes, settings.seed, settings.suite)
        starts = range(0, len(seqs), settings.batch)
        tally = ChainTally(record)

        def run_batch(b: int) -> Any:
            start = starts[b]
            part = seqs[start : start + settings.batch]
            if policy == "expert":
                ctrl: Any = ExpertController([s for s, _, _ in part], noise=0.0, seed=seed)
            elif policy == "random":
                ctrl = RandomController(len(part), seed=seed)
            else:
                ctrl = policy(len(part), partial(eval_instruction, paraphrases=settings.paraphrases), first=start)
            env = TabletopVecEnv.for_sequences(part, settings.image_size, settings.gripper_size)
            videos = min(len(part), max(0, record - start))  # the first `record` chains, whichever batch holds them
            return run_chains(ctrl, part, env, settings.max_steps, record=videos, progress=progress,
                              position=worker_slot(), hold=settings.hold and callable(policy))  # fmt: skip

        for res in map_batches(run_batch, len(starts), settings.workers):
            tally.add(res)
        return tally.outcome(settings.chain_len)

    def generate(self, out: Path, settings: TabletopGenerate, encoder: Any = None, progress: bool = True,
                 overwrite: bool = False, resume: bool = False) -> dict[str, Any]:  # fmt: skip
        return generate_split(out, settings, encoder, progress=progress, overwrite=overwrite, resume=resume)

    def start_observations(self, settings: TabletopEval, n: int) -> tuple[dict[str, np.ndarray], list[str]]:
        """First observations of the first `n` evaluation chains and each chain's first instruction."""
        from vampo.envs.tabletop.chains import eval_sequences
        from vampo.envs.tabletop.env import TabletopVecEnv

        seqs = eval_sequences(n, settings.chain_len, settings.scenes, settings.seed, settings.suite)
        env = TabletopVecEnv.for_sequences(seqs, settings.image_size, settings.gripper_size)
        states = {k: np.stack([np.asarray(st[k]) for _, st, _ in seqs]) for k in ("robot_obs", "scene_obs")}
        obs = env.reset(states=states)
        return dict(obs), [eval_instruction(chain[0], settings.paraphrases) for _, _, chain in seqs]


ENV = Tabletop()
