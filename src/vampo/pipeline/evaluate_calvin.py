"""`vampo evaluate` on the REAL CALVIN benchmark: CALVIN's chains, envs and task checker, our chain loop.

The same `run_chains` loop as the built-in benchmark (DESIGN.md §6), on a `CalvinVecEnv` of `batch` PyBullet
envs built from the dataset's validation config; the chains are CALVIN's fixed evaluation sequences and every
subtask is instructed with CALVIN's validation sentence (`new_playtable_validation.yaml`). Needs calvin_env and
calvin_models installed (docs/benchmark.md, "Real CALVIN").
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vampo.runlog import RunLog

log = logging.getLogger(__name__)

STAGE = "evaluate_calvin"


@dataclass
class CalvinEvaluateConfig:
    # CALVIN dataset root (e.g. .../dataset/task_D_D, or task_ABC_D for ABC→D); its validation/ configures the env.
    dataset_path: str = ""
    # "shipped" (the packaged tiny policy), "random" (the lower reference) or a policy folder.
    policy: str = "shipped"
    # Replace the policy's VPM with this VPM folder (e.g. a post-trained one); None keeps the policy's own.
    vpm: str | None = None
    # CALVIN evaluates 1000 chains.
    num_chains: int = 1000
    # CALVIN's chains have 5 subtasks; fewer keeps each chain's prefix.
    chain_len: int = 5
    # PyBullet envs stepped together (one batched policy call per control step); 1 is CALVIN's own setting.
    batch: int = 1
    # CALVIN's per-subtask step budget (EP_LEN).
    max_steps: int = 360
    # Chains whose static-camera video is written to videos/.
    record: int = 0
    # 0: CALVIN's fixed list; another seed draws num_chains of its 1000 sequences at random.
    seed: int = 0
    # Seeds the VPM's x_T and the AGM's noise during control (and the random policy).
    policy_seed: int = 0


class CalvinPolicyController:
    """`PolicyController` instructed with CALVIN's validation sentences instead of the tabletop paraphrases."""

    def __init__(self, policy: Any, n: int, encoder: Any, annotations: dict[str, str], seed: int = 0):
        from vampo.eval.closed_loop import PolicyController

        self.inner = PolicyController(policy, n, encoder, policy.cfg.cameras, seed=seed,
                                      instruction=annotations.__getitem__)  # fmt: skip
        self.annotations = annotations

    def begin(self, state, tasks, mask):
        idx = np.flatnonzero(mask)
        missing = sorted({tasks[i] for i in idx if tasks[i] not in self.annotations})
        if missing:
            raise ValueError(f"no CALVIN validation instruction for task(s) {missing}")
        self.inner.begin(state, tasks, mask)

    def act(self, obs, state, mask):
        return self.inner.act(obs, state, mask)


def evaluate_calvin(
    cfg: CalvinEvaluateConfig,
    out: str | Path,
    policy: Any = None,
    encoder: Any = None,
    env: Any = None,
    sequences: list | None = None,
    annotations: dict[str, str] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run `cfg.num_chains` CALVIN chains; writes results.json, metrics.jsonl, config.yaml and videos/ under `out`.

    `env` (a `CalvinVecEnv`), `sequences` ((scene, state, chain) triples) and `annotations` (task → sentence)
    default to CALVIN's own (`make_calvin_env`, `calvin_sequences`, `calvin_annotations`); pass them to reuse
    envs across calls or to test without CALVIN.
    """
    from vampo.envs.calvin import calvin_annotations, calvin_sequences, make_calvin_env
    from vampo.eval.closed_loop import RandomController, run_chains
    from vampo.pipeline.evaluate import ChainTally, load_policy

    if cfg.num_chains < 1 or cfg.batch < 1 or cfg.max_steps < 1:
        raise ValueError("num_chains, batch and max_steps must be >= 1")
    if cfg.policy == "expert":
        raise ValueError("policy=expert: there are no scripted experts for real CALVIN (use shipped, random or PATH)")
    if env is None and not cfg.dataset_path:
        raise ValueError("dataset_path is required: a CALVIN dataset root such as .../task_D_D")
    if sequences is None:
        sequences = calvin_sequences(cfg.num_chains, seed=cfg.seed, chain_len=cfg.chain_len)
    sequences = list(sequences)[: cfg.num_chains]
    out = Path(out)
    runlog = RunLog(out, cfg)
    if policy is None and cfg.policy != "random":
        policy = load_policy(cfg.policy, cfg.vpm)
    if cfg.policy != "random":
        if annotations is None:
            annotations = calvin_annotations()
        if encoder is None:
            from vampo.data.text import SentenceEncoder

            encoder = SentenceEncoder()
    if env is None:
        env = make_calvin_env(cfg.dataset_path, min(cfg.batch, len(sequences)))
    width = min(cfg.batch, env.num_envs)
    tally = ChainTally(cfg.record)
    for start in range(0, len(sequences), width):
        part = sequences[start : start + width]
        part_env = env if len(part) == env.num_envs else env.subset(len(part))
        if cfg.policy == "random":
            ctrl: Any = RandomController(len(part), seed=cfg.policy_seed)
        else:
            ctrl = CalvinPolicyController(policy, len(part), encoder, annotations, seed=cfg.policy_seed)
        tally.add(run_chains(ctrl, part, cfg.max_steps, record=tally.videos_wanted, progress=progress, env=part_env))
        done = tally.completed
        log.info("CALVIN chains %d/%d, avg_len so far %.3f", len(done), len(sequences), np.mean(done))
    result = tally.finish(cfg.chain_len, out, runlog, benchmark="calvin", dataset_path=cfg.dataset_path,
                          policy=cfg.policy)  # fmt: skip
    log.info("CALVIN avg_len %.3f over %d chains (%s)", result["avg_len"], result["num_chains"], cfg.policy)
    return result
