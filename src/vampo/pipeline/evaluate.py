"""`vampo evaluate --env NAME`: closed-loop evaluation of a policy in any registered environment.

The environment plug-in (`vampo.envs.protocol.get_env`) runs its own loop and scores it by its own metric — CALVIN's
chain protocol on the tabletop and on real CALVIN (success in a row, Avg Len), per-task success on MetaWorld; this
stage loads the policy, wires it to the environment through `PolicyController`, and writes the run folder:
results.json, metrics.jsonl, config.yaml, videos/.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from vampo.envs.protocol import Environment, EvalOutcome, EvalSettings, get_env
from vampo.envs.tabletop.environment import TabletopEval
from vampo.train import BOOKKEEPING, RunFolder, read_run, resolve_device

log = logging.getLogger(__name__)

STAGE = "evaluate"
REFERENCE_POLICIES = ("expert", "random")


@dataclass
class EvaluateConfig:
    """`vampo evaluate`: which policy, in which environment (`env.name` picks it, and the rest of `env.*`)."""

    PRESET_STAGE = STAGE  # `preset: NAME` in a mapping of this config loads configs/{STAGE}_{NAME}.yaml

    # "shipped" (the packaged tiny policy, the full benchmark), "shipped:suite" (the demo suite's head on the same
    # VPM), "expert" or "random" (the references), or a policy folder.
    policy: str = "shipped"
    # Replace the policy's VPM with this VPM folder (e.g. a post-trained one); None keeps the policy's own.
    vpm: str | None = None
    # The environment and its evaluation settings (chains, episodes, scenes, tasks, camera sizes, …).
    env: EvalSettings = field(default_factory=TabletopEval)
    # Chains / episodes whose static-camera video is written to videos/.
    record: int = 2
    # Seeds the VPM's x_T and the AGM's noise during control (and the random policy, the expert noise).
    policy_seed: int = 0
    # Actions of each predicted chunk executed before the policy is asked again; 0: the whole chunk (VPP's).
    execute: int = 0
    # Diagnostic: each chain acts on another chain's first-step features (a derangement of the batch at every call),
    # keeping its own instruction and proprioception. A policy that acts on what its VPM sees then fails.
    shuffle_features: bool = False
    # The dtype of the VPM's first step in control: "fp32", or "bf16" (autocast; 1.7× faster on a CPU with AVX512-BF16
    # for the tiny VPM, 8× slower on one without bf16 units, features within 0.4 % of fp32; the heads stay fp32).
    feature_dtype: str = "fp32"
    # Where a learned policy runs: "auto" (CUDA when present), "cpu", "cuda" or "cuda:N". The environments stay on
    # the CPU; observations go to the policy's device and action chunks come back.
    device: str = "auto"


def load_policy(policy: str, vpm: str | None = None) -> Any:
    """A shipped policy ("shipped", "shipped:NAME") or a policy folder, optionally with another VPM folder swapped
    in."""
    from vampo.models.assets import load_shipped_policy, shipped_name
    from vampo.models.policy import VideoActionPolicy
    from vampo.models.vpm import VideoPredictionModel

    name = shipped_name(policy)
    if name is None and not Path(policy).is_dir():
        raise FileNotFoundError(f"evaluate config key 'policy': folder not found: {policy} (or use shipped, "
                                "shipped:suite, expert, random)")  # fmt: skip
    new_vpm = VideoPredictionModel.from_pretrained(vpm) if vpm is not None else None
    if name is not None:
        p = load_shipped_policy(name)
        if new_vpm is not None:
            p.vpm = new_vpm
        return p.eval()
    return VideoActionPolicy.from_pretrained(policy, vpm=new_vpm)


def check_env_settings(settings: EvalSettings, env: Environment, stage: str = "evaluate") -> None:
    """Raise naming `stage`'s `env.*` key that cannot work in `env` (settings of another environment, a bad value)."""
    if not isinstance(settings, env.eval_settings):
        raise ValueError(f"{stage} config key 'env': settings of {type(settings).__name__} for environment "
                         f"{env.name!r}")  # fmt: skip
    try:
        settings.validate()
    except ValueError as e:
        raise ValueError(f"{stage} config key {e}") from e


def check_config(cfg: EvaluateConfig, env: Environment) -> None:
    """Raise naming the key that cannot work, before anything is loaded."""
    check_env_settings(cfg.env, env)
    if cfg.record < 0:
        raise ValueError(f"evaluate config key 'record' must be >= 0, got {cfg.record}")
    if cfg.execute < 0:
        raise ValueError(f"evaluate config key 'execute' must be >= 0 (0: the whole chunk), got {cfg.execute}")
    from vampo.eval.controller import FEATURE_DTYPES

    if cfg.feature_dtype not in FEATURE_DTYPES:
        raise ValueError(f"evaluate config key 'feature_dtype' must be one of {list(FEATURE_DTYPES)}, got "
                         f"{cfg.feature_dtype!r}")  # fmt: skip
    if cfg.policy in REFERENCE_POLICIES and (cfg.execute or cfg.shuffle_features):
        raise ValueError(f"evaluate config keys 'execute' / 'shuffle_features' need a learned policy, not "
                         f"policy={cfg.policy}")  # fmt: skip
    if cfg.policy in REFERENCE_POLICIES and cfg.vpm is not None:
        raise ValueError(f"evaluate config key 'vpm': policy={cfg.policy} has no VPM to replace")


def evaluate(cfg: EvaluateConfig, out: str | Path, policy: Any = None, encoder: Any = None, progress: bool = True,
             resume: bool = False, environment: Environment | None = None) -> dict[str, Any]:  # fmt: skip
    """Run the evaluation into `out`; returns results.json's content.

    `policy` (a loaded policy) replaces `cfg.policy`'s loading (the demo passes its models, `cfg.policy` then
    names the row); `environment` replaces the registered plug-in (an env reused across calls, tests).
    """
    env = environment if environment is not None else get_env(cfg.env.name)
    check_config(cfg, env)
    out = Path(out)
    device = resolve_device(cfg.device)  # a CUDA request on a CPU machine fails here, before the run folder
    with RunFolder(out, STAGE, cfg, resume=resume, exempt=(*BOOKKEEPING, "device")) as run:
        if run.resumed and (read_run(out) or {}).get("finished") and (out / "results.json").is_file():
            return json.loads((out / "results.json").read_text())
        if cfg.policy in REFERENCE_POLICIES:
            controller: Any = cfg.policy
        else:
            learned = policy if policy is not None else load_policy(cfg.policy, cfg.vpm)
            if isinstance(learned, torch.nn.Module):  # any object with predict_actions works; modules move
                learned = learned.to(device)
            controller = policy_factory(learned, encoder, cfg.policy_seed, cfg.execute, cfg.shuffle_features,
                                        cfg.feature_dtype)  # fmt: skip
        outcome = env.evaluate(cfg.env, controller, seed=cfg.policy_seed, record=cfg.record, progress=progress)
        result = write_results(outcome, cfg, out, run)
        run.finish()
    headline = f"avg_len {result['avg_len']:.3f} over {result['num_chains']} chains" if outcome.metric == "chains" \
        else f"mean success {result['mean_success']:.3f} over {len(result['per_task'])} tasks"  # fmt: skip
    log.info("%s: %s (%s)", env.name, headline, cfg.policy)
    return result


def policy_factory(policy: Any, encoder: Any, seed: int, execute: int = 0, shuffle_features: bool = False,
                   feature_dtype: str = "fp32") -> Any:  # fmt: skip
    """`factory(n, instruction, first)` → a PolicyController of `policy` for n envs running chains first … first+n−1
    (the environments' PolicyFactory)."""
    from vampo.eval.controller import PolicyController, uses_sentence_embeddings

    if encoder is None and uses_sentence_embeddings(policy):
        from vampo.data.text import SentenceEncoder

        encoder = SentenceEncoder()

    def factory(n: int, instruction: Any, first: int = 0) -> PolicyController:
        return PolicyController(policy, n, encoder, policy.cfg.cameras, instruction, seed, execute, shuffle_features,
                                feature_dtype, first)  # fmt: skip

    return factory


def write_results(outcome: EvalOutcome, cfg: EvaluateConfig, out: Path, run: RunFolder) -> dict[str, Any]:
    """results.json (summary, per-task table, one row per chain or episode), videos/ and the metrics rows."""
    from vampo.eval.video import write_video

    for stem, frames in outcome.videos:
        write_video(frames, out / "videos" / f"{stem}.gif", fps=outcome.fps)
    units = "chains" if outcome.metric == "chains" else "episodes"
    result = {"env": cfg.env.name, "policy": cfg.policy, "metric": outcome.metric, **outcome.summary,
              "per_task": dict(sorted(outcome.per_task.items())), units: outcome.units}  # fmt: skip
    (out / "results.json").write_text(json.dumps(result, indent=1))
    for i, (task, t) in enumerate(sorted(outcome.per_task.items())):
        run.log(i, task=task, success_rate=t["success_rate"], attempts=t["attempts"])
    scalars = {k: v for k, v in outcome.summary.items() if isinstance(v, int | float) and not isinstance(v, bool)}
    run.log(len(outcome.per_task), **scalars)
    return result
