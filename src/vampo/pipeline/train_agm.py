"""Stage 2/4: train the Video Former + AGM on first-step features of a frozen VPM (`vampo train-agm`).

    L_action = E_{σ,ε} λ(σ)·||D_φ(a + σε, σ, c_a) − a||²,  σ_data = 0.5  (EDM; σ density per `agm.sigma_density`)

c_a = (Video Former(first-step features of both cameras), goal of the instruction). Features come from ONE VPM
forward at σ_0 = 700 under no_grad: by default extracted once per window before training (`feature_cache`,
one seeded x_T per window; 5× faster at tiny scale), or from a fresh x_T per window and step as VPP trains.
Runs in the training chassis (`vampo.train`): OUT/run.json, config.yaml, metrics.jsonl, tb/, checkpoints/
(resumable) and OUT/policy/ (VideoActionPolicy). At every `loop.eval_every` it scores held-out action MSE and, with
`closed_loop`, runs the policy in an environment (`env.*`, as `vampo evaluate` takes them).
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
from torch import Tensor, nn
from torch.utils.data import Dataset
from tqdm.auto import tqdm

from vampo.envs.protocol import Environment, EvalSettings, get_env
from vampo.envs.tabletop.environment import TabletopEval
from vampo.eval.controller import FEATURE_DTYPES, uses_sentence_embeddings
from vampo.models.policy import VideoActionPolicy, load_goal_encoder
from vampo.models.presets import PolicyConfig, policy_preset
from vampo.models.vpm import VideoPredictionModel
from vampo.pipeline.cache_stage import CacheStageConfig, open_cache
from vampo.train import LoopConfig, Trainer, sample_indices
from vampo.train.stage import stage_run

log = logging.getLogger(__name__)

STAGE = "train_agm"


@dataclass
class TrainAGMConfig(CacheStageConfig):
    """`vampo train-agm`: the cache and loop (CacheStageConfig), the frozen VPM and the policy to train."""

    PRESET_STAGE = STAGE  # `preset: NAME` in a mapping of this config loads configs/{STAGE}_{NAME}.yaml

    # Diffusers-layout VPM folder (from `vampo pretrain-vpm` or GRPO post-training).
    vpm: str = ""
    # Policy (Video Former + AGM) preset: tiny, tiny_pooled, tiny_coarse, vpp. None = `tiny` for a fresh init, and
    # the stored architecture of `init` when fine-tuning (given with `init`, it must match that folder's config).
    policy: str | None = None
    # Copy the VPM into OUT/policy/vpm (a self-contained policy folder); false: OUT/policy/vampo_policy.json names
    # the `vpm` folder instead (relative to OUT/policy), one copy of an SVD-size VPM for every head trained on it.
    save_vpm: bool = True
    # Extract first-step features once per training window (one seeded x_T each) instead of rerunning the
    # frozen VPM every step: at tiny scale the VPM forward is 5× the cost of the Video Former + AGM step. The
    # cache is N·F·tokens·C fp16 in RAM (1746 tiny windows: 1.4 GB unpooled, 85 MB pooled): off at SVD scale.
    feature_cache: bool = True
    # The dtype the frozen VPM's first step runs in when features are extracted: "bf16" (autocast) is 1.7× faster
    # on a CPU with bf16 units, features within 0.4 % of fp32; evaluate the policy with the same `feature_dtype`.
    feature_dtype: str = "fp32"
    # A .safetensors file the feature cache is kept in (None: RAM only). It is reused when its recorded key — the
    # VPM's weights, the latent cache, the windows, the seed, the batch, the dtype and the policy's pooling — is
    # this run's, and (re)written otherwise: training another head on the same VPM and cache (a proprio=false
    # variant, a recipe change) then skips the extraction (21 min for 26 k tiny windows on 2 cores). One file per
    # rank under torchrun (`.rankN` before the suffix).
    feature_file: str | None = None
    # Train on the first N windows of `latents` only (0 = all); the demo's AGM retrain uses a subset.
    max_windows: int = 0
    # Train on every k-th of those windows. Cached windows start every 4 frames and overlap by 7 of 8, so a
    # stride keeps every episode's variety at 1/k of the feature cache's RAM (per tiny window 0.79 MB of
    # unpooled 16 × 16 maps, 49 KB with the preset's feature_pool 4: 32 k windows need 25 GB or 1.6 GB).
    window_stride: int = 1
    # Snap the executed gripper action to ±1 (CALVIN's binary gripper); None keeps the preset's. MetaWorld's
    # experts grip with partial effort, so its data wants False (docs/metaworld.md).
    binarize_gripper: bool | None = None
    # A fresh head reads proprioception (robot_obs) when its preset does (tiny, tiny_pooled); false: it does not,
    # as VPP's head (the AGM then sees only the VPM's features and the instruction). None keeps the preset's.
    proprio: bool | None = None
    # A fresh head's training σ density ln σ ~ N(sigma_p_mean, sigma_p_std²) (AGMConfig p_mean / p_std, stored with
    # the policy); None keeps the preset's. A fine-tune (`init`) keeps init's.
    sigma_p_mean: float | None = None
    sigma_p_std: float | None = None
    # A policy folder whose `goal_encoder/` (VPP's OpenAI CLIP text tower, e.g. a `vampo convert vpp` output) a
    # fresh head with goal "openai_clip" (the vpp preset) embeds its goals with; None otherwise.
    goal_encoder: str | None = None
    # A policy folder, or "shipped" / "shipped:suite", whose Video Former + AGM weights start training (the demo
    # retrains the base AGM on post-trained features this way); None = a fresh init of preset `policy`.
    init: str | None = None
    # Std of Gaussian noise added to each element of a training sample's goal vector, fresh every step (0: none).
    # The suite's unseen evaluation sentences lie 0.53 (up to 0.79) from their task's nearest training paraphrase
    # in MiniLM's unit-norm space, and its on/off pairs no closer than paraphrases of one task (0.71 vs 0.72):
    # trained on 5 points per task the head answers an unseen sentence arbitrarily. 0.025 (noise of norm ≈ 0.5 in
    # 384 dims) trains it on a neighbourhood that size; measured: +0.05 first subtasks over its control on 100
    # chains, inside their noise, and the bulb still fails (docs/results.md). Not in a preset.
    goal_noise: float = 0.0
    # Probability that a training sample's goal is moved to a random point of the segment between it and a training
    # goal of its exclusive twin — the task the scene rules out while this one is due (open/close drawer, slider
    # left/right, LED on/off, bulb on/off; `vampo.envs.tabletop.tasks.EXCLUSIVE_TWINS`), fresh every step. The
    # goal then names the fixture and the scene has to say which way: the suite's unseen sentences sit as near the
    # twin's training sentences as their own ("make the light bulb go dark": 0.696 vs 0.687), where a head that
    # reads the direction from the sentence turns the bulb the wrong way (docs/results.md). 1.0: the goal tells
    # nothing of the direction. Windows of tasks without a twin keep their goal. 0: off.
    goal_twin_mix: float = 0.0
    # Run the policy closed loop at every `loop.eval_every` and at the end, in `env` with `feature_dtype` features,
    # and log its headline (closed_loop_first and closed_loop_avg_len for chains, closed_loop_mean_success for
    # per-task episodes). Held-out action MSE does not rank heads for the closed loop (docs/results.md): this is
    # the gate a recipe change wants. 100 chains of the tiny suite take ~3 min on 2 cores.
    closed_loop: bool = False
    # That evaluation's environment and settings, as `vampo evaluate`'s `env.*` (env.suite, env.scenes, …).
    env: EvalSettings = field(default_factory=TabletopEval)
    # The loop (the cache must hold `latents_gripper`: `vampo encode` with gripper=true; held-out: action MSE).
    loop: LoopConfig = field(default_factory=lambda: LoopConfig(lr=1e-4, batch_size=16))


class _Heads(nn.Module):
    """The trainable part of the policy, as one module for checkpoints."""

    def __init__(self, policy: VideoActionPolicy):
        super().__init__()
        self.video_former = policy.video_former
        self.agm = policy.agm


def _inputs(policy: VideoActionPolicy, batch: dict, device: torch.device):
    from vampo.data.latents import collate_latents

    b = collate_latents(batch)
    if "latents_gripper" not in b and len(policy.cfg.cameras) > 1:
        raise ValueError("the latent cache has no 'latents_gripper'; re-encode with gripper=true")
    first = [b["latents"][:, 0].to(device)]
    if len(policy.cfg.cameras) > 1:
        first.append(b["latents_gripper"][:, 0].to(device))
    tokens, goal = policy.text_of(b)
    proprio = None
    if policy.uses_proprio:
        if "robot_obs" not in b:
            raise ValueError("the latent cache has no 'robot_obs', which this policy's AGM reads; re-encode it")
        proprio = b["robot_obs"].to(device).float()  # (B, 15)
    return first, tokens, goal, b["actions"].to(device).float(), proprio


@dataclass
class FeatureCache:
    """First-step features of a set of windows, with what the AGM loss needs beside them."""

    tokens: Tensor  # (N, F, n_cams·h·w, C_feat) fp16 — the Video Former's input
    goal: Tensor  # (N, D_goal)
    actions: Tensor  # (N, K, 7)
    proprio: Tensor | None  # (N, 15) robot_obs, for heads that read it


@torch.no_grad()
def extract_features(
    policy: VideoActionPolicy,
    dataset: Dataset,
    indices: list[int],
    batch_size: int,
    seed: int,
    progress: bool = True,
    autocast: torch.dtype | None = None,
) -> FeatureCache:
    """Features of windows `indices` (cache row r = window indices[r]); the batch at row i is drawn with
    generator seed (seed, i): the same cache on every run. `autocast`: the VPM's dtype (None: fp32)."""
    if not indices:
        raise ValueError("extract_features got no windows to extract")
    device = policy._device()
    toks: Tensor | None = None  # (N, F, T, C), allocated once: a list + cat would need twice the RAM
    goals, acts, props = [], [], []
    starts = range(0, len(indices), batch_size)
    for i in tqdm(starts, desc="first-step features", disable=not progress, dynamic_ncols=True):
        items = [dataset[j] for j in indices[i : i + batch_size]]
        first, tokens, goal, actions, proprio = _inputs(policy, items, device)
        g = torch.Generator(device=device).manual_seed(seed * 1_000_003 + i)
        feats = policy.features(first, tokens, g, autocast)  # (b, F, T, C)
        if toks is None:
            toks = torch.empty((len(indices), *feats.shape[1:]), dtype=torch.float16)
        toks[i : i + len(items)] = feats.to("cpu", torch.float16)
        goals.append(goal.float().cpu())
        acts.append(actions.cpu())
        if proprio is not None:
            props.append(proprio.cpu())
    assert toks is not None  # indices is non-empty
    return FeatureCache(toks, torch.cat(goals), torch.cat(acts), torch.cat(props) if props else None)


def _rank_file(path: Path, info) -> Path:
    return path if info.world_size == 1 else path.with_name(f"{path.stem}.rank{info.rank}{path.suffix}")


def feature_key(cfg: TrainAGMConfig, policy: VideoActionPolicy, windows: list[int]) -> dict[str, str]:
    """What a stored feature cache must have been extracted from to be reused: sha256 of the frozen weights (the
    VPM, text and goal encoders: all but the heads), the latent cache (its folder and meta.json), the window list,
    and the settings that change a feature."""
    h = hashlib.sha256()
    for name, t in sorted(policy.state_dict().items()):
        if name.startswith(("video_former.", "agm.")):  # the heads being trained do not make the features
            continue
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    latents = Path(cfg.latents).resolve()
    meta = (latents / "meta.json").read_bytes() if (latents / "meta.json").is_file() else b""
    return {
        "frozen_sha256": h.hexdigest(),
        "latents": str(latents),
        "latents_meta_sha256": hashlib.sha256(meta).hexdigest(),
        "windows_sha256": hashlib.sha256(json.dumps(windows).encode()).hexdigest(),
        "seed": str(cfg.loop.seed),
        "batch_size": str(cfg.loop.batch_size),  # the x_T of a window depends on its batch (extract_features)
        "feature_dtype": cfg.feature_dtype,
        "feature_pool": str(policy.cfg.feature_pool),
        "num_frames": str(policy.cfg.video_former.num_frames),
        "cameras": ",".join(policy.cfg.cameras),
    }


def load_feature_file(path: Path, key: dict[str, str]) -> FeatureCache | None:
    """The cache stored at `path` if it was extracted under `key`, else None (and why, in the log)."""
    if not path.is_file():
        return None
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        stored = f.metadata() or {}
        if stored != key:
            changed = sorted(k for k in key.keys() | stored.keys() if key.get(k) != stored.get(k))
            log.warning("feature_file %s was extracted under other %s; extracting again", path, changed)
            return None
        t = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open has no __iter__)
    log.info("features of %d windows read from %s", t["tokens"].shape[0], path)
    return FeatureCache(t["tokens"], t["goal"], t["actions"], t.get("proprio"))


def save_feature_file(path: Path, cache: FeatureCache, key: dict[str, str]) -> None:
    """Write `cache` with its key as metadata (to a temporary name first: a killed run leaves no half file)."""
    from safetensors.torch import save_file

    items = {"tokens": cache.tokens, "goal": cache.goal, "actions": cache.actions}
    if cache.proprio is not None:
        items["proprio"] = cache.proprio
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file({k: v.contiguous() for k, v in items.items()}, str(tmp), metadata=key)
    tmp.replace(path)


@torch.no_grad()
def heldout_action_mse(policy: VideoActionPolicy, dataset: Dataset, indices: list[int], seed: int = 0,
                       chunk: int | None = None, autocast: torch.dtype | None = None) -> float:  # fmt: skip
    """Mean squared error of sampled action chunks (the AGM's own steps) against the expert chunks, `chunk`
    windows per VPM call (None = all at once; 256 windows of VPP's two 256² cameras take ≈ 170 GB); `autocast`:
    the VPM's dtype, as the features were extracted for training (None: fp32)."""
    device = policy._device()
    step = chunk or len(indices)
    g = torch.Generator(device=device).manual_seed(seed)
    errors = []
    for i in range(0, len(indices), step):
        first, tokens, goal, actions, proprio = _inputs(policy, [dataset[j] for j in indices[i : i + step]], device)
        feats = policy.features(first, tokens, g, autocast)
        pred = policy.agm.sample(policy.agm_cond(feats, goal, proprio), g)  # (b, K, 7)
        errors.append((pred - actions) ** 2)
    return float(torch.cat(errors).mean())


def noisy_goal(goal: Tensor, std: float, g: torch.Generator) -> Tensor:
    """goal + std·ε, ε ~ N(0, I) drawn from `g` (the step's generator: a resumed run draws the same noise)."""
    if std == 0:
        return goal
    return goal + std * torch.randn(goal.shape, generator=g, device=g.device).to(goal.device, goal.dtype)


def window_strings(dataset: Dataset, key: str, indices: list[int]) -> list[str]:
    """String `key` (`task`, `lang`) of windows `indices`: from a latent cache's metadata, else item by item."""
    if hasattr(dataset, "strings"):
        every = dataset.strings(key)
        return [every[j] for j in indices]
    return [str(dataset[j].get(key, "")) for j in indices]


def twin_goal_table(policy: VideoActionPolicy, dataset: Dataset, windows: list[int], tasks: list[str],
                    device: torch.device) -> dict[str, Tensor]:  # fmt: skip
    """Per task of `tasks` (those of `windows`), the goals of its distinct training instructions (n_lang, D_goal):
    the points `goal_twin_mix` moves a twin's goal towards."""
    from vampo.data.latents import collate_latents

    langs = window_strings(dataset, "lang", windows)
    first: dict[tuple[str, str], int] = {}
    for w, t, lang in zip(windows, tasks, langs, strict=True):
        first.setdefault((t, lang), w)
    table: dict[str, list[Tensor]] = {}
    with torch.no_grad():
        for (t, _), w in sorted(first.items()):
            goal = policy.text_of(collate_latents([dataset[w]]))[1][0]
            table.setdefault(t, []).append(goal.float().to(device))
    return {t: torch.stack(v) for t, v in table.items()}


def twin_mixed_goal(goal: Tensor, tasks: list[str], table: dict[str, Tensor], p: float,
                    g: torch.Generator) -> Tensor:  # fmt: skip
    """With probability p per sample: goal + λ(goal' − goal), λ ~ U(0, 1), goal' a random row of table[twin of the
    sample's task] (docs/design.md §4); the draws come from `g`, the step's generator (a resumed run repeats them)."""
    from vampo.envs.tabletop.tasks import EXCLUSIVE_TWINS

    if p == 0:
        return goal
    u, lam, pick = torch.rand((3, goal.shape[0]), generator=g, device=g.device).cpu()
    out = goal.clone()
    for i, task in enumerate(tasks):
        bank = table.get(EXCLUSIVE_TWINS.get(task, ""))
        if bank is None or u[i] >= p:
            continue
        other = bank[min(int(pick[i] * len(bank)), len(bank) - 1)].to(goal.device, goal.dtype)
        out[i] = goal[i] + lam[i].item() * (other - goal[i])
    return out


def closed_loop_metrics(policy: VideoActionPolicy, settings: EvalSettings, env: Environment, seed: int,
                        feature_dtype: str = "fp32", encoder=None) -> dict[str, float]:  # fmt: skip
    """The closed-loop headline of `policy` in `env` (chains: first-subtask success and Avg Len; episodes: mean
    success), by the same loop and controller as `vampo evaluate` with the whole chunk executed."""
    from vampo.pipeline.evaluate import policy_factory

    factory = policy_factory(policy, encoder, seed, feature_dtype=feature_dtype)
    outcome = env.evaluate(settings, factory, seed=seed, record=0, progress=False)
    s = outcome.summary
    if outcome.metric == "chains":
        return {"closed_loop_first": float(s["success_in_a_row"][0]), "closed_loop_avg_len": float(s["avg_len"])}
    return {"closed_loop_mean_success": float(s["mean_success"])}


def proprio_of(dataset: Dataset, indices: list[int]) -> Tensor:
    """`robot_obs` (n, 15) of windows `indices` (the statistics a fresh head standardises proprioception by)."""
    rows = []
    for j in indices:
        item = dataset[j]
        if "robot_obs" not in item:
            raise ValueError(f"latent cache window {j} has no 'robot_obs', which this policy's AGM reads; re-encode it")
        rows.append(torch.as_tensor(item["robot_obs"]).float())
    return torch.stack(rows)


def _with_density(preset: PolicyConfig, cfg: TrainAGMConfig) -> PolicyConfig:
    """`preset` with the lognormal training density of `cfg.sigma_p_mean` / `cfg.sigma_p_std` where they are set."""
    if cfg.sigma_p_mean is None and cfg.sigma_p_std is None:
        return preset
    if preset.agm.sigma_density != "lognormal":
        raise ValueError(f"train-agm config keys 'sigma_p_mean' / 'sigma_p_std' set a lognormal density; preset "
                         f"{cfg.policy!r} trains with {preset.agm.sigma_density!r}")  # fmt: skip
    if cfg.sigma_p_std is not None and not cfg.sigma_p_std > 0:
        raise ValueError(f"train-agm config key 'sigma_p_std' must be > 0, got {cfg.sigma_p_std}")
    a = preset.agm
    a = replace(a, p_mean=a.p_mean if cfg.sigma_p_mean is None else cfg.sigma_p_mean,
                p_std=a.p_std if cfg.sigma_p_std is None else cfg.sigma_p_std)  # fmt: skip
    return replace(preset, agm=a)


def build_policy(cfg: TrainAGMConfig, vpm: VideoPredictionModel, device: torch.device) -> VideoActionPolicy:
    """The policy to train: `cfg.init` loaded as it is (architecture and heads), or preset `cfg.policy`, fresh."""
    if cfg.init is not None:
        from vampo.models.assets import policy_dir

        src = policy_dir(cfg.init, "train-agm config key 'init'")
        # a named preset (with the density keys, which a preset like `suite` sets) must match init's
        expected = None if cfg.policy is None else _with_density(policy_preset(cfg.policy), cfg)
        try:
            policy = VideoActionPolicy.from_pretrained(src, expected=expected, vpm=vpm, clip_path=cfg.clip_path)
        except ValueError as e:
            if expected is None:
                raise
            raise ValueError(f"train-agm config keys 'policy' ({cfg.policy}) and 'init' disagree: {e}; set "
                             "policy=null to fine-tune init's own architecture") from e  # fmt: skip
        if cfg.binarize_gripper is not None:
            policy.cfg = replace(policy.cfg, binarize_gripper=cfg.binarize_gripper)
        if cfg.proprio is not None and cfg.proprio != policy.uses_proprio:
            raise ValueError(f"train-agm config key 'proprio' ({cfg.proprio}) differs from init's AGM (proprio_dim="
                             f"{policy.cfg.agm.proprio_dim}); a fine-tune keeps init's inputs")  # fmt: skip
        for key, have in (("sigma_p_mean", policy.cfg.agm.p_mean), ("sigma_p_std", policy.cfg.agm.p_std)):
            if getattr(cfg, key) is not None and getattr(cfg, key) != have:
                raise ValueError(f"train-agm config key {key!r} ({getattr(cfg, key)}) differs from init's AGM "
                                 f"({have}); a fine-tune keeps init's training density")  # fmt: skip
        return policy.to(device)
    with torch.random.fork_rng():
        torch.manual_seed(cfg.loop.seed)
        text = vpm.text_encoder_or(cfg.clip_path)
        preset = policy_preset(cfg.policy or "tiny")
        if cfg.binarize_gripper is not None:
            preset = replace(preset, binarize_gripper=cfg.binarize_gripper)
        if cfg.proprio is False:
            preset = replace(preset, agm=replace(preset.agm, proprio_dim=0))
        elif cfg.proprio and not preset.agm.proprio_dim:
            raise ValueError(f"train-agm config key 'proprio': preset {cfg.policy or 'tiny'!r} has no proprioception "
                             "input (VPP's head)")  # fmt: skip
        preset = _with_density(preset, cfg)
        goal = None
        if preset.goal == "openai_clip":
            if cfg.goal_encoder is None:
                raise ValueError(f"train-agm: preset {cfg.policy!r} embeds goals with VPP's OpenAI CLIP text tower; "
                                 "set goal_encoder=POLICY_DIR (a `vampo convert vpp` output)")  # fmt: skip
            goal = load_goal_encoder(Path(cfg.goal_encoder))
        return VideoActionPolicy(vpm, preset, text, goal).to(device)


def train_agm(
    cfg: TrainAGMConfig,
    out: str | Path,
    resume: bool = False,
    dataset: Dataset | None = None,
    progress: bool = True,
):
    """Run the stage; returns the final metrics (incl. held-out action MSE of 10-step samples)."""
    out = Path(out)
    if not cfg.vpm:
        raise ValueError("train-agm config key 'vpm' is empty: give a VPM checkpoint folder")
    if cfg.max_windows < 0:
        raise ValueError(f"train-agm config key 'max_windows' must be >= 0, got {cfg.max_windows}")
    if cfg.window_stride < 1:
        raise ValueError(f"train-agm config key 'window_stride' must be >= 1, got {cfg.window_stride}")
    if cfg.feature_file is not None and not cfg.feature_cache:
        raise ValueError("train-agm config key 'feature_file' keeps the feature cache on disk: it needs "
                         "feature_cache=true")  # fmt: skip
    if not cfg.goal_noise >= 0:
        raise ValueError(f"train-agm config key 'goal_noise' must be >= 0, got {cfg.goal_noise}")
    if not 0 <= cfg.goal_twin_mix <= 1:
        raise ValueError(f"train-agm config key 'goal_twin_mix' is a probability in [0, 1], got {cfg.goal_twin_mix}")
    if cfg.feature_dtype not in FEATURE_DTYPES:
        raise ValueError(f"train-agm config key 'feature_dtype' must be one of {list(FEATURE_DTYPES)}, "
                         f"got {cfg.feature_dtype!r}")  # fmt: skip
    env = None
    if cfg.closed_loop:  # the environment's settings fail here, before the run folder and the features
        from vampo.pipeline.evaluate import check_env_settings

        env = get_env(cfg.env.name)
        check_env_settings(cfg.env, env, "train-agm")
    dataset, train_n, eval_ds, held = open_cache(cfg, "train-agm", dataset)
    if cfg.max_windows:
        train_n = min(train_n, cfg.max_windows)
    train_idx = list(range(0, train_n, cfg.window_stride))
    # The run folder before the minutes of feature extraction, not after.
    with stage_run(out, STAGE, cfg, cfg.loop, resume) as sr:
        device = sr.device
        windows = sr.shard(train_idx)  # this rank's windows: its feature cache holds only these
        tasks: list[str] = []
        if cfg.goal_twin_mix > 0:  # from the cache's metadata, so a cache without twins fails before the features
            from vampo.envs.tabletop.tasks import EXCLUSIVE_TWINS

            tasks = window_strings(dataset, "task", windows)
            if not set(tasks) & {EXCLUSIVE_TWINS.get(t) for t in tasks}:
                raise ValueError(f"train-agm config key 'goal_twin_mix' ({cfg.goal_twin_mix}): no task of "
                                 f"{cfg.latents} has its exclusive twin among the training windows (tasks "
                                 f"{sorted(set(tasks))}; twins: {sorted(EXCLUSIVE_TWINS)})")  # fmt: skip
        vpm = VideoPredictionModel.from_pretrained(cfg.vpm).to(device).requires_grad_(False)
        policy = build_policy(cfg, vpm, device)
        heads = _Heads(policy)
        cache = None
        if cfg.feature_cache:
            file = None if cfg.feature_file is None else _rank_file(Path(cfg.feature_file), sr.info)
            key = None if file is None else feature_key(cfg, policy, windows)
            cache = None if file is None else load_feature_file(file, key)
            if cache is None:
                cache = extract_features(policy, dataset, windows, cfg.loop.batch_size, cfg.loop.seed,
                                         progress and sr.info.is_main, FEATURE_DTYPES[cfg.feature_dtype])  # fmt: skip
                if file is not None:
                    save_feature_file(file, cache, key)
        if policy.uses_proprio and cfg.init is None:  # a fresh head standardises proprioception by its own data
            # all training windows (not this rank's share), so the statistics do not depend on the world size
            own = cache is not None and len(windows) == len(train_idx)
            policy.agm.set_proprio_stats(cache.proprio if own else proprio_of(dataset, train_idx))
        twins = twin_goal_table(policy, dataset, windows, tasks, device) if cfg.goal_twin_mix > 0 else {}
        trainer = Trainer(cfg.loop, heads, policy.trainable_parameters(), run=sr.run, info=sr.info, desc="train-agm")

        def mixed(goal: Tensor, rows: list[int], g: torch.Generator) -> Tensor:
            if cfg.goal_twin_mix > 0:
                goal = twin_mixed_goal(goal, [tasks[r] for r in rows], twins, cfg.goal_twin_mix, g)
            return noisy_goal(goal, cfg.goal_noise, g)

        def loss_fn(i: int, g: torch.Generator):
            rows = sample_indices(len(windows), cfg.loop.batch_size, g)
            if cache is not None:
                j = torch.tensor(rows)
                feats = cache.tokens[j].to(device).float()  # (b, F, T, C)
                goal, actions = cache.goal[j].to(device), cache.actions[j].to(device)
                goal = mixed(goal, rows, g)
                proprio = None if cache.proprio is None else cache.proprio[j]
                return policy.agm.loss(actions, policy.agm_cond(feats, goal, proprio), g), {}, actions.shape[0]
            first, tokens, goal, actions, proprio = _inputs(policy, [dataset[windows[r]] for r in rows], device)
            goal = mixed(goal, rows, g)
            return policy.loss(first, tokens, goal, actions, g, proprio=proprio), {}, actions.shape[0]

        autocast = FEATURE_DTYPES[cfg.feature_dtype]
        encoder = None
        if env is not None and uses_sentence_embeddings(policy):
            from vampo.data.text import SentenceEncoder

            encoder = SentenceEncoder()  # once, not at every evaluation

        def evaluate(i: int) -> dict[str, float]:
            out = {}
            if held:  # chunks of a batch per VPM call
                out["heldout_action_mse"] = heldout_action_mse(policy, eval_ds, held, cfg.loop.seed,
                                                               cfg.loop.batch_size, autocast)  # fmt: skip
            if env is not None:
                out.update(closed_loop_metrics(policy, cfg.env, env, cfg.loop.seed, cfg.feature_dtype, encoder))
            return out

        use_eval = bool(held) or env is not None
        metrics = trainer.fit(trainer.supervised(loss_fn), evaluate if use_eval else None, resume=resume)
        if sr.info.is_main:
            # the heads hold the EMA (when on); without a VPM copy the folder names cfg.vpm
            policy.save_pretrained(out / "policy", save_vpm=cfg.save_vpm, vpm_ref=cfg.vpm)
        sr.run.finish()
    return metrics
