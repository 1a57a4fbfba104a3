"""`vampo analyze er`: effective rank of J = ∂a/∂v at evaluation states, base vs post-trained (paper Table 2).

Every policy is evaluated on the SAME states: the same first frames (both cameras) and instructions, the same
VPM x_T (seed policy_seed + i for state i), AGM initial noise and projection P (see
`vampo.eval.coupling.policy_jacobians`), so differences in ER come from the weights alone. States are, by
default, the first observations of the evaluation episodes of `vampo evaluate` in the environment `env` (the same
settings give the same chains or episodes), or the first-frame latents and text of windows of a latent cache.

Writes OUT/er.json ({name: {avg_er, avg_err, avg_entropy_er, er_max, states, cumulative_spectrum,
per_state_er}}), OUT/er_spectrum.png, OUT/metrics.jsonl and OUT/config.yaml.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from vampo.envs.protocol import EvalSettings, get_env
from vampo.envs.tabletop.environment import TabletopEval
from vampo.pipeline.report import plot_spectrum
from vampo.train import RunFolder, resolve_device, torch_threads

if TYPE_CHECKING:
    from vampo.models.policy import VideoActionPolicy

log = logging.getLogger(__name__)

STAGE = "analyze_er"

# The scalar entries of a policy's er.json row (logged to metrics.jsonl; the CLI prints them).
SUMMARY_KEYS = ("avg_er", "avg_err", "avg_entropy_er", "er_max", "states")

# Latent-cache key holding each camera's frames (as `vampo encode` writes them).
CAMERA_LATENT_KEYS = {"rgb_static": "latents", "rgb_gripper": "latents_gripper"}


@dataclass
class AnalyzeERConfig:
    """`vampo analyze er`: which policies, on which states, with which projection and noise."""

    PRESET_STAGE = STAGE  # `preset: NAME` in a mapping of this config loads configs/{STAGE}_{NAME}.yaml

    # Name → "shipped" (the packaged tiny policy) or a policy folder; all are compared on the same states.
    policies: dict[str, str] = field(default_factory=lambda: {"base": "shipped"})
    # Name → VPM folder swapped into that policy (e.g. the post-trained VPM); names not listed keep their own.
    vpm: dict[str, str] = field(default_factory=dict)
    # Evaluation states J is taken at (Avg ER is the mean over them).
    states: int = 32
    # A latent cache folder whose windows (evenly spaced) give the states; None = the evaluation's start states.
    latents: str | None = None
    # The environment whose evaluation episodes start at the states (the same settings as `vampo evaluate` give the
    # same start states: on the tabletop the chains of scene D, ABC→D's unseen variant).
    env: EvalSettings = field(default_factory=TabletopEval)
    # J is taken along p random orthonormal directions of v (J·P, ER_max = min(d_a, p)); None = the full J.
    projection_dim: int | None = 64
    # Seeds the VPM's x_T, the AGM's initial noise and the projection P (the same for every policy).
    policy_seed: int = 0
    # torch CPU threads (0 = torch's default; the tiny models run fastest, and steadiest, on 1).
    threads: int = 0
    # Where the policies run: "auto" (CUDA when present), "cpu", "cuda" or "cuda:N".
    device: str = "auto"


@dataclass
class ERStates:
    """The evaluation states: pixels (env) or first-frame latents (cache), and the instruction of each."""

    instructions: list[str]  # (N,) the instruction the policy is given at each state
    frames: dict[str, np.ndarray] | None = None  # camera → uint8 (N, H, W, 3) first observations (env source)
    latents: dict[str, Tensor] | None = None  # camera → (N, C, h, w) scaled first-frame latents (cache source)
    lang_emb: Tensor | None = None  # (N, 384) sentence embeddings of `instructions` (MiniLM-conditioned policies)
    robot_obs: Tensor | None = None  # (N, 15) proprioception at each state (for AGMs that read it)

    def __len__(self) -> int:
        return len(self.instructions)


def check_config(cfg: AnalyzeERConfig) -> None:
    """Raise naming the key whose value cannot work, before anything is loaded."""
    if cfg.states < 1:
        raise ValueError(f"{STAGE} config key 'states': must be >= 1, got {cfg.states}")
    if cfg.projection_dim is not None and cfg.projection_dim < 1:
        raise ValueError(f"{STAGE} config key 'projection_dim': must be >= 1 or null, got {cfg.projection_dim}")
    for key in ("policies", "vpm"):
        bad = {k: v for k, v in getattr(cfg, key).items() if not isinstance(k, str) or not isinstance(v, str)}
        if bad:
            raise ValueError(f"{STAGE} config key {key!r}: names and folders must be strings, got {bad}")
    if cfg.threads < 0:
        raise ValueError(f"{STAGE} config key 'threads': must be >= 0, got {cfg.threads}")


def load_policies(cfg: AnalyzeERConfig) -> dict[str, VideoActionPolicy]:
    """The policies of `cfg.policies` (with `cfg.vpm` swapped in); errors name the key and the missing folder."""
    from vampo.pipeline.evaluate import load_policy

    if not cfg.policies:
        raise ValueError(f"{STAGE} config key 'policies' is empty: give name=shipped or name=POLICY_FOLDER")
    unknown = sorted(set(cfg.vpm) - set(cfg.policies))
    if unknown:
        raise ValueError(f"{STAGE} config key 'vpm': {unknown} name no policy (policies: {sorted(cfg.policies)})")
    from vampo.models.assets import shipped_name

    for name, path in cfg.policies.items():
        if shipped_name(path) is None and not Path(path).is_dir():
            raise FileNotFoundError(f"{STAGE} config key 'policies.{name}': policy folder not found: {path} "
                                    "(or use shipped)")  # fmt: skip
    for name, path in cfg.vpm.items():
        if not Path(path).is_dir():
            raise FileNotFoundError(f"{STAGE} config key 'vpm.{name}': VPM folder not found: {path}")
    return {name: load_policy(path, cfg.vpm.get(name)) for name, path in cfg.policies.items()}


def env_states(cfg: AnalyzeERConfig) -> ERStates:
    """First observations of the first `cfg.states` evaluation episodes of `cfg.env` and their instructions."""
    obs, instructions = get_env(cfg.env.name).start_observations(cfg.env, cfg.states)
    frames = {k: v for k, v in obs.items() if k.startswith("rgb_")}  # camera → (N, H, W, 3) uint8
    robot = torch.as_tensor(np.asarray(obs["robot_obs"]), dtype=torch.float32)  # (N, 15)
    return ERStates(list(instructions), frames=frames, robot_obs=robot)


def latent_states(cfg: AnalyzeERConfig) -> ERStates:
    """First-frame latents and text of `cfg.states` evenly spaced windows of the latent cache `cfg.latents`."""
    from vampo.data.latents import collate_latents, open_latents

    ds = open_latents(cfg.latents, STAGE)
    n = min(cfg.states, len(ds))
    if n < cfg.states:
        log.warning("%s holds %d windows; using all of them (states=%d asked)", cfg.latents, n, cfg.states)
    idx = np.linspace(0, len(ds) - 1, n).round().astype(int)  # spread over episodes, not adjacent frames
    b = collate_latents([ds[int(i)] for i in idx])
    latents = {cam: b[key][:, 0].float() for cam, key in CAMERA_LATENT_KEYS.items() if key in b}  # (N, C, h, w)
    lang = list(b["lang"]) if "lang" in b else [""] * n
    robot = b["robot_obs"].float() if "robot_obs" in b else None  # (N, 15)
    return ERStates(lang, latents=latents, lang_emb=b["lang_emb"].float(), robot_obs=robot)


def policy_inputs(policy: VideoActionPolicy, states: ERStates) -> tuple[list[Tensor], Tensor, Tensor, Tensor | None]:
    """(first-frame latents per camera (N, C, h, w), text tokens (N, L, D), goal (N, D_goal), robot_obs (N, 15)
    or None when the policy's AGM does not read it) for `policy`."""
    if states.frames is not None:
        first = policy.encode_observation(states.frames)
    else:
        assert states.latents is not None
        missing = [c for c in policy.cfg.cameras if c not in states.latents]
        if missing:
            keys = [CAMERA_LATENT_KEYS.get(c, c) for c in missing]
            raise ValueError(f"latent cache has no {keys} for camera(s) {missing}; re-encode with gripper=true")
        first = [states.latents[c].to(policy._device()) for c in policy.cfg.cameras]
    if policy.vpm.cfg.cond.text_encoder == "clip":
        tokens, goal = policy.text(states.instructions)
    else:
        if states.lang_emb is None:
            raise ValueError("the states have no sentence embeddings for a MiniLM-conditioned policy")
        tokens, goal = policy.text(states.lang_emb)
    proprio = None
    if policy.uses_proprio:
        if states.robot_obs is None:
            raise ValueError("the states have no robot_obs, which this policy's AGM reads (re-encode the cache)")
        proprio = states.robot_obs.to(policy._device())
    return first, tokens, goal, proprio


def analyze_er(
    cfg: AnalyzeERConfig,
    out: str | Path,
    policies: dict[str, VideoActionPolicy] | None = None,
    encoder: Any = None,
    progress: bool = True,
    resume: bool = False,
) -> dict[str, dict[str, Any]]:
    """Avg ER / ERR / entropy ER of J = ∂a/∂v per policy on shared states; writes er.json and er_spectrum.png.

    `policies` (name → loaded `VideoActionPolicy`) replaces `cfg.policies`/`cfg.vpm` (the demo passes its
    models); `encoder` embeds instructions (default `vampo.data.text.SentenceEncoder`).
    """
    from tqdm.auto import tqdm

    from vampo.analysis import effective_rank
    from vampo.eval.coupling import coupling_report, policy_jacobians

    check_config(cfg)
    if policies is not None:
        if not policies:
            raise ValueError("analyze_er: the policies argument is empty")
        cfg = dataclasses.replace(cfg, policies={name: "in-memory" for name in policies}, vpm={})
    else:
        policies = load_policies(cfg)
    out = Path(out)
    device = resolve_device(cfg.device)  # a CUDA request on a CPU machine fails before the run folder
    with RunFolder(out, STAGE, cfg, resume=resume, exempt=("device",)) as runlog, torch_threads(cfg.threads):
        states = latent_states(cfg) if cfg.latents else env_states(cfg)
        if states.lang_emb is None and any(p.vpm.cfg.cond.text_encoder != "clip" for p in policies.values()):
            if encoder is None:
                from vampo.data.text import SentenceEncoder

                encoder = SentenceEncoder()
            states.lang_emb = torch.from_numpy(np.asarray(encoder.encode(states.instructions), np.float32))
        results: dict[str, dict[str, Any]] = {}
        for step, (name, policy) in enumerate(policies.items()):
            t0 = time.time()
            policy = policy.to(device)
            first, tokens, goal, proprio = policy_inputs(policy, states)
            bar = None if not progress else (lambda it, name=name: tqdm(it, desc=f"ER {name}", leave=False))
            jacs = policy_jacobians(policy, first, tokens, goal, cfg.projection_dim, cfg.policy_seed, progress=bar,
                                    proprio=proprio)  # fmt: skip
            rep = coupling_report(jacs)
            results[name] = {
                "avg_er": rep["avg_er"],
                "avg_err": rep["avg_err"],
                "avg_entropy_er": rep["avg_entropy_er"],
                "er_max": rep["er_max"],
                "states": rep["num_states"],
                "cumulative_spectrum": rep["cumulative_spectrum"],
                "per_state_er": [effective_rank(j) for j in jacs],
            }
            wall = round(time.time() - t0, 2)
            runlog.log(step, policy=name, wall_s=wall, **{k: results[name][k] for k in SUMMARY_KEYS})
            log.info("%s: Avg ER %.3f, Avg ERR %.4f over %d states (%.1f s)", name, rep["avg_er"], rep["avg_err"],
                     rep["num_states"], wall)  # fmt: skip
        (out / "er.json").write_text(json.dumps(results, indent=1))
        plot_spectrum(results, out / "er_spectrum.png")
        runlog.finish()
    return results
