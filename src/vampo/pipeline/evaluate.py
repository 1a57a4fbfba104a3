"""`vampo evaluate`: closed-loop chains by CALVIN's protocol on the built-in benchmark (scene D for ABC→D)."""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vampo.runlog import RunLog

log = logging.getLogger(__name__)

STAGE = "evaluate"


@dataclass
class EvaluateConfig:
    # "shipped" (the packaged tiny policy), "expert" or "random" (references), or a policy folder.
    policy: str = "shipped"
    # Replace the policy's VPM with this VPM folder (e.g. a post-trained one); None keeps the policy's own.
    vpm: str | None = None
    # CALVIN uses 1000 chains; 100 keeps a CPU run to minutes (the CI is reported with the numbers).
    num_chains: int = 100
    # 5 for CALVIN, 10 for L-CALVIN.
    chain_len: int = 5
    # ABC→D: evaluate on the scene variant not seen in training.
    scenes: list[str] = field(default_factory=lambda: ["D"])
    # Fixes the list of chains, as CALVIN's fixed evaluation sequences.
    seed: int = 0
    # CALVIN's per-subtask step budget.
    max_steps: int = 360
    # Chains stepped together in one vectorised env (one batched policy call per control step).
    batch: int = 100
    # Frame sizes of the env cameras (the tiny policy's VAE resizes to its own input size).
    image_size: int = 64
    gripper_size: int = 32
    # Chains whose static-camera video is written to videos/.
    record: int = 2
    # Seeds the VPM's x_T and the AGM's noise during control.
    policy_seed: int = 0


def load_policy(policy: str, vpm: str | None = None) -> Any:
    """The shipped tiny policy or a policy folder, optionally with another VPM folder swapped in."""
    from vampo.models.assets import load_shipped_policy
    from vampo.models.policy import VideoActionPolicy
    from vampo.models.vpm import VideoPredictionModel

    new_vpm = VideoPredictionModel.from_pretrained(vpm) if vpm is not None else None
    if policy == "shipped":
        p = load_shipped_policy()
        if new_vpm is not None:
            p.vpm = new_vpm
        return p.eval()
    if not Path(policy).is_dir():
        raise FileNotFoundError(f"policy folder not found: {policy} (or use shipped, expert, random)")
    return VideoActionPolicy.from_pretrained(policy, vpm=new_vpm)


def make_controller(cfg: EvaluateConfig, scenes: list[str], policy: Any = None, encoder: Any = None) -> Any:
    from vampo.eval.closed_loop import ExpertController, PolicyController, RandomController

    if cfg.policy == "expert":
        return ExpertController(scenes, noise=0.0, seed=cfg.policy_seed)
    if cfg.policy == "random":
        return RandomController(len(scenes), seed=cfg.policy_seed)
    if encoder is None:
        from vampo.data.text import SentenceEncoder

        encoder = SentenceEncoder()
    return PolicyController(policy, len(scenes), encoder, policy.cfg.cameras, seed=cfg.policy_seed)


class ChainTally:
    """Chain results gathered over batches of `run_chains`, and the run folder's results.json written from them."""

    def __init__(self, record: int = 0):
        self.record = record  # chains whose video is kept
        self.completed: list[int] = []
        self.per_task: dict[str, dict[str, float]] = {}
        self.chains: list[dict[str, Any]] = []
        self.videos: list[np.ndarray] = []
        self.t0 = time.time()

    @property
    def videos_wanted(self) -> int:
        return max(0, self.record - len(self.videos))

    def add(self, res: Any) -> None:
        """Fold in one `run_chains` result (an `EvalResult`)."""
        self.completed += [c.completed for c in res.chains]
        self.chains += res.to_json()["chains"]
        self.videos += res.videos
        for task, t in res.per_task.items():
            acc = self.per_task.setdefault(task, {"attempts": 0, "successes": 0})
            acc["attempts"] += t["attempts"]
            acc["successes"] += t["successes"]

    def finish(self, chain_len: int, out: Path, runlog: RunLog, **extra: Any) -> dict[str, Any]:
        """Summary (success in a row, Avg Len + CI), videos/, results.json and the metrics row; returns the result."""
        from vampo.eval.protocol import summarize_chains
        from vampo.eval.video import write_video

        for t in self.per_task.values():
            t["success_rate"] = t["successes"] / t["attempts"]
        summary = summarize_chains(self.completed, chain_len)
        summary["wall_s"] = round(time.time() - self.t0, 2)
        for i, v in enumerate(self.videos):
            write_video(v, out / "videos" / f"chain_{i:02d}.gif", fps=15)
        result = {**summary, **extra, "per_task": dict(sorted(self.per_task.items())), "chains": self.chains}
        (out / "results.json").write_text(json.dumps(result, indent=1))
        runlog.log(0, **{k: v for k, v in summary.items() if isinstance(v, int | float)})
        runlog.close()
        return result


def evaluate(
    cfg: EvaluateConfig, out: str | Path, policy: Any = None, encoder: Any = None, progress: bool = True
) -> dict[str, Any]:
    """Run `cfg.num_chains` chains; writes results.json, metrics.jsonl, config.yaml and videos/ under `out`."""
    from vampo.envs.tabletop.chains import eval_sequences
    from vampo.eval.closed_loop import run_chains

    out = Path(out)
    runlog = RunLog(out, cfg)
    if policy is None and cfg.policy not in ("expert", "random"):
        policy = load_policy(cfg.policy, cfg.vpm)
    seqs = eval_sequences(cfg.num_chains, cfg.chain_len, cfg.scenes, seed=cfg.seed)
    tally = ChainTally(cfg.record)
    for start in range(0, len(seqs), cfg.batch):
        part = seqs[start : start + cfg.batch]
        ctrl = make_controller(cfg, [s for s, _, _ in part], policy, encoder)
        tally.add(run_chains(ctrl, part, cfg.max_steps, cfg.image_size, cfg.gripper_size,
                             record=tally.videos_wanted, progress=progress))  # fmt: skip
    result = tally.finish(cfg.chain_len, out, runlog, policy=cfg.policy)
    log.info("avg_len %.3f over %d chains (%s)", result["avg_len"], result["num_chains"], cfg.policy)
    return result
