"""`vampo demo --env NAME`: the whole method of docs/design.md §1 in one environment, ending in the paper's Table 1.

    data (scripted experts) → latent cache → base policy (shipped, or built here) → GRPO post-training of the VPM
      → AGM retrained on the post-trained VPM's first-step features → evaluate three variants → report

Rows (docs/design.md §8): `base`; `post_vpm` (post-trained VPM + the original AGM); `post_vpm_post_agm`
(post-trained VPM + the retrained AGM); with `control`, `post_agm` (the base VPM + the base AGM retrained the same
way on its features: what the retrain does without post-training). Every row is evaluated on the same chains or episodes
with the same policy noise, and the two VPMs are compared on the same held-out windows from the same x_T. The run
folder holds one sub-folder per stage, each a run folder of its own; a re-run with the same --out skips finished
stages and resumes interrupted ones, and refuses (naming the keys) when the settings changed.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from vampo.envs.protocol import GenerateSettings, get_env
from vampo.envs.tabletop.generate import TabletopGenerate
from vampo.pipeline.analyze import AnalyzeERConfig
from vampo.pipeline.encode import EncodeConfig
from vampo.pipeline.evaluate import EvaluateConfig
from vampo.pipeline.post_train import PostTrainConfig
from vampo.pipeline.pretrain_vpm import PretrainVPMConfig
from vampo.pipeline.report import CONTROL, ROWS, build_report, write_report_md
from vampo.pipeline.train_agm import TrainAGMConfig
from vampo.train import BOOKKEEPING, RunFolder, stage_status, torch_threads

log = logging.getLogger(__name__)

STAGE = "demo"
__all__ = ["CONTROL", "ROWS", "DemoConfig", "demo"]


@dataclass
class DemoConfig:
    """`vampo demo`: the environment, the base policy, the data, and one config per stage."""

    PRESET_STAGE = STAGE  # `preset: NAME` in a mapping of this config loads configs/{STAGE}_{NAME}.yaml

    # The environment of every part below (its data, evaluation and start states); `--env` picks its presets.
    env: str = "tabletop"
    # The base video action policy: "shipped" (the packaged tiny tabletop policy), "shipped:suite" (its VPM with
    # the demo suite's head, for env.suite=fixtures), "build" (fine-tune `init_vpm` on
    # this environment's clips with `base_vpm`, then a fresh Video Former + AGM with `base_agm`), or a policy folder.
    base: str = "shipped"
    # The VPM a "build" base is fine-tuned from ("shipped" = the packaged tabletop VPM, whose VAE also encodes the
    # other environments' frames), or a VPM folder.
    init_vpm: str = "shipped"
    # A CALVIN-layout root holding training/ and validation/; None = record both with the built-in experts.
    data: str | None = None
    # Demonstrations to post-train on (the shipped VPM's own 48 episodes, seed 0; its AGM saw a 1000-episode
    # split) and held-out ones for the latent metrics (another seed); their `split` is set by the demo.
    train_data: GenerateSettings = field(default_factory=lambda: TabletopGenerate(episodes=48, seed=0))
    val_data: GenerateSettings = field(default_factory=lambda: TabletopGenerate(episodes=8, seed=1))
    # Windows of the latent cache: the base VPM's clip (8 frames, 4 steps apart) and the AGM's chunk.
    encode: EncodeConfig = field(default_factory=lambda: EncodeConfig(num_frames=8, frame_stride=4, every=8))
    # Subsampling of the validation windows (its own `every`/`limit`; the rest as `encode`).
    val_every: int = 8
    val_limit: int = 0
    # A "build" base: the VPM fine-tuned from `init_vpm`, and the AGM trained fresh on its features.
    base_vpm: PretrainVPMConfig = field(default_factory=PretrainVPMConfig)
    base_agm: TrainAGMConfig = field(default_factory=TrainAGMConfig)
    # GRPO on the base VPM (policy/latents/heldout_latents are filled in by the demo).
    post_train: PostTrainConfig = field(default_factory=PostTrainConfig)
    # The AGM retrain on post-trained features, from the base AGM's heads (vpm/latents/init are filled in).
    train_agm: TrainAGMConfig = field(default_factory=TrainAGMConfig)
    # Also run that retrain on the base VPM's features and evaluate it as row `post_agm`: a retrain changes the head
    # by itself, so `post_vpm_post_agm − post_agm` is what post-training adds (one more retrain and evaluation).
    control: bool = False
    # Closed-loop evaluation of every row (policy is filled in by the demo).
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)
    # Chain environments: also evaluate every row on chains of this length, on the same seeds (10 = L-CALVIN);
    # 0 skips it.
    long_chains: int = 0
    # Effective rank of ∂a/∂v per row (policies are filled in by the demo); states=0 skips it. Its states are the
    # evaluation's starts ("env") or held-out cache windows ("cache").
    er: AnalyzeERConfig = field(default_factory=AnalyzeERConfig)
    er_states: Literal["env", "cache"] = "env"
    # Held-out windows for latent L1/cos and action MSE (the first N of the validation cache), the ODE steps
    # predicting them, and the seed of their x_T (both VPMs start from the same noise).
    heldout: int = 32
    latent_steps: int = 10
    seed: int = 0
    # Held-out clips decoded side by side (expert | base | post-trained) into videos/.
    videos: int = 3
    # torch CPU threads for the stages that do not set their own.
    threads: int = 2


def check_config(cfg: DemoConfig) -> None:
    """Raise naming the key that cannot work, before anything runs."""
    get_env(cfg.env)
    for key, name in (("train_data", cfg.train_data.name), ("val_data", cfg.val_data.name),
                      ("evaluate.env", cfg.evaluate.env.name)):  # fmt: skip
        if name != cfg.env:
            raise ValueError(f"demo config key '{key}.name' is {name!r} but env is {cfg.env!r} (one environment per "
                             "demo; `--env NAME` loads its presets)")  # fmt: skip
    if cfg.er.latents is not None:
        raise ValueError("demo config key 'er.latents': set by the demo (er_states: cache uses its validation cache)")
    for key in ("threads", "heldout", "latent_steps"):
        if getattr(cfg, key) < 1:
            raise ValueError(f"demo config key {key!r} must be >= 1, got {getattr(cfg, key)}")
    if cfg.long_chains < 0 or (cfg.long_chains and not hasattr(cfg.evaluate.env, "chain_len")):
        raise ValueError(f"demo config key 'long_chains' ({cfg.long_chains}) needs a chain environment and must be "
                         f">= 0; {cfg.evaluate.env.name} has no chains")  # fmt: skip
    if cfg.videos < 0 or cfg.val_every < 1 or cfg.val_limit < 0:
        raise ValueError("demo config keys 'videos', 'val_limit' must be >= 0 and 'val_every' >= 1")
    if cfg.base != "build" and _shipped_name(cfg.base) is None and not (Path(cfg.base) / "vampo_policy.json").is_file():
        raise FileNotFoundError(f"demo config key 'base': {cfg.base} is not a policy folder (no vampo_policy.json); "
                                "use shipped, shipped:suite, build, or a folder from `vampo train-agm`")  # fmt: skip


def _shipped_name(value: str) -> str | None:
    from vampo.models.assets import shipped_name

    return shipped_name(value)


def _shipped(name: str = "tiny") -> Path:
    from vampo.models.assets import shipped_policy_dir

    return shipped_policy_dir(name)


def _vpm_of(policy: Path) -> Path:
    from vampo.models.policy import vpm_dir

    return vpm_dir(policy)


# ---- stages: each skipped when finished under the same settings, resumed when interrupted ----------------------


def _run_stage(stage: str, fn: Any, cfg: Any, run: Path, exempt: tuple[str, ...] = BOOKKEEPING, **kw: Any) -> None:
    status = stage_status(run, stage, cfg, exempt=exempt)
    if status != "finished":
        fn(cfg, run, resume=status == "partial", **kw)


def data_stage(cfg: DemoConfig, out: Path, encoder: Any) -> Path:
    """The CALVIN-layout root: the user's (checked), or training/ and validation/ recorded by the experts here."""
    from vampo.data.record import STAGE as RECORD

    if cfg.data is not None:
        root = Path(cfg.data)
        for split in ("training", "validation"):
            if not (root / split / "ep_start_end_ids.npy").is_file():
                raise FileNotFoundError(f"demo config key 'data': {root / split} is not a CALVIN-layout split")
        return root
    env, root = get_env(cfg.env), out / "data"
    for gen in (replace(cfg.train_data, split="training"), replace(cfg.val_data, split="validation")):
        gen.validate()  # what the generator stores in the split's run record (resolved task lists)
        status = stage_status(root / gen.split, RECORD, gen)
        if status != "finished":  # an interrupted split resumes at its last finished batch
            env.generate(root, gen, encoder, progress=True, resume=status == "partial")
    return root


def encode_stage(cfg: DemoConfig, data: Path, vae: Path, out: Path) -> tuple[Path, Path]:
    """Latent caches out/cache/{train,val} of both splits; the validation one subsampled by its own every/limit."""
    from vampo.pipeline.encode import encode

    train = encode(replace(cfg.encode, data=str(data / "training"), vae=str(vae)), out / "cache" / "train",
                   resume=True)  # fmt: skip
    val_cfg = replace(cfg.encode, data=str(data / "validation"), vae=str(vae), every=cfg.val_every,
                      limit=cfg.val_limit)  # fmt: skip
    return train, encode(val_cfg, out / "cache" / "val", resume=True)


def base_stage(cfg: DemoConfig, cache: tuple[Path, Path], out: Path) -> Path:
    """The base policy folder: shipped, given, or built (VPM fine-tuned from `init_vpm`, then a fresh AGM)."""
    from vampo.pipeline.pretrain_vpm import STAGE as PRETRAIN
    from vampo.pipeline.pretrain_vpm import pretrain_vpm
    from vampo.pipeline.train_agm import STAGE as TRAIN_AGM
    from vampo.pipeline.train_agm import train_agm

    if _shipped_name(cfg.base) is not None:
        return _shipped(_shipped_name(cfg.base))
    if cfg.base != "build":
        return Path(cfg.base)
    pv = replace(cfg.base_vpm, init=str(_init_vpm(cfg.init_vpm)), latents=str(cache[0]), heldout_latents=str(cache[1]))
    _run_stage(PRETRAIN, pretrain_vpm, pv, out / "base_vpm", exempt=BOOKKEEPING + pv.loop.resume_exempt())
    ba = replace(cfg.base_agm, vpm=str(out / "base_vpm" / "vpm"), latents=str(cache[0]), heldout_latents=str(cache[1]),
                 init=None)  # fmt: skip
    _run_stage(TRAIN_AGM, train_agm, ba, out / "base_agm", exempt=BOOKKEEPING + ba.loop.resume_exempt())
    return out / "base_agm" / "policy"


def encoding_vpm(cfg: DemoConfig) -> Path:
    """The VPM whose VAE encodes the caches: the base policy's (a built base starts from `init_vpm`'s)."""
    if _shipped_name(cfg.base) is not None:
        return _vpm_of(_shipped(_shipped_name(cfg.base)))
    return _init_vpm(cfg.init_vpm) if cfg.base == "build" else _vpm_of(Path(cfg.base))


def _init_vpm(init_vpm: str) -> Path:
    name = _shipped_name(init_vpm)
    path = _vpm_of(_shipped(name)) if name is not None else Path(init_vpm)
    if not (path / "unet").is_dir():
        raise FileNotFoundError(f"demo config key 'init_vpm': {path} is not a VPM folder (no unet/)")
    return path


def post_train_stage(pt: PostTrainConfig, vpm_dir: Path, cache: tuple[Path, Path], run: Path) -> Path:
    """GRPO on `vpm_dir` with the demo's caches into `run`."""
    from vampo.pipeline.post_train import STAGE as POST_TRAIN
    from vampo.pipeline.post_train import post_train

    pt = replace(pt, policy=str(vpm_dir), latents=str(cache[0]), heldout_latents=str(cache[1]))
    _run_stage(POST_TRAIN, post_train, pt, run, exempt=BOOKKEEPING + pt.loop.resume_exempt())
    return run / "policy"


def train_agm_stage(ta: TrainAGMConfig, vpm: Path, init: Path, cache: tuple[Path, Path], run: Path) -> Path:
    """Video Former + AGM on `vpm`'s features, from `init`'s heads, into `run`."""
    from vampo.pipeline.train_agm import STAGE as TRAIN_AGM
    from vampo.pipeline.train_agm import train_agm

    ta = replace(ta, vpm=str(vpm), latents=str(cache[0]), heldout_latents=str(cache[1]), init=str(init))
    _run_stage(TRAIN_AGM, train_agm, ta, run, exempt=BOOKKEEPING + ta.loop.resume_exempt())
    return run / "policy"


def evaluate_stage(cfg: DemoConfig, name: str, policy: Any, encoder: Any, out: Path,
                   chain_len: int = 0) -> dict[str, Any]:  # fmt: skip
    """Row `name` on the evaluation's chains or episodes; `chain_len` > 0: on chains of that length instead."""
    from vampo.pipeline.evaluate import STAGE as EVALUATE
    from vampo.pipeline.evaluate import evaluate

    run, ev = out / "eval" / name, replace(cfg.evaluate, policy=name)
    if chain_len:
        run, ev = out / "eval" / f"{name}_L{chain_len}", replace(ev, env=replace(ev.env, chain_len=chain_len))
    if stage_status(run, EVALUATE, ev, exempt=BOOKKEEPING) == "finished":
        return json.loads((run / "results.json").read_text())
    return evaluate(ev, run, policy=policy, encoder=encoder, resume=(run / "run.json").is_file())


def er_stage(cfg: DemoConfig, policies: dict[str, Any], encoder: Any, cache: tuple[Path, Path],
             out: Path) -> dict[str, Any]:  # fmt: skip
    from vampo.pipeline.analyze import STAGE as ANALYZE
    from vampo.pipeline.analyze import analyze_er

    er = replace(cfg.er, env=cfg.evaluate.env, latents=str(cache[1]) if cfg.er_states == "cache" else None)
    # The resolved config names the in-memory policies the demo passes (as analyze_er records them).
    recorded = replace(er, policies={name: "in-memory" for name in policies}, vpm={})
    status = stage_status(out / "er", ANALYZE, recorded, exempt=BOOKKEEPING)
    if status == "finished":
        return json.loads((out / "er" / "er.json").read_text())
    return analyze_er(er, out / "er", policies, encoder, resume=status == "partial")


# ---- held-out visual dynamics and actions ---------------------------------------------------------------------


def _to_uint8(frames: Tensor) -> np.ndarray:
    """(F, 3, S, S) in [−1, 1] → (F, S, S, 3) uint8."""
    return ((frames.clamp(-1, 1) + 1) * 127.5).round().byte().permute(0, 2, 3, 1).numpy()


@torch.no_grad()
def write_heldout_videos(vae: Any, preds: dict[str, Tensor], x0: Tensor, n: int, out: Path) -> list[Path]:
    """GIFs of `n` held-out windows, decoded and tiled: expert | one column per prediction."""
    from vampo.eval.video import side_by_side, write_video
    from vampo.models.vae import decode

    paths = []
    for i in range(min(n, x0.shape[0])):
        clips = {"expert": x0[i : i + 1], **{k: v[i : i + 1] for k, v in preds.items()}}
        videos = {k: _to_uint8(decode(vae, v)[0]) for k, v in clips.items()}  # (F, S, S, 3) each
        paths.append(write_video(side_by_side(videos, scale=3), out / f"heldout_{i:02d}.gif", fps=3))
    return paths


def heldout_visual(base_vpm: Any, post_vpm: Any, val_cache: Path, n: int, steps: int, seed: int, videos: int,
                   video_dir: Path) -> dict[str, Any]:  # fmt: skip
    """Latent L1/cos of both VPMs on the first `n` held-out windows from the same x_T, paired changes, GIFs."""
    from vampo.data.latents import LatentDataset
    from vampo.eval.protocol import paired_bootstrap_diff
    from vampo.eval.video import latent_metrics
    from vampo.pipeline.pretrain_vpm import heldout_predictions

    val = LatentDataset(val_cache)
    idx = list(range(min(n, len(val))))
    preds, x0 = heldout_predictions({"base": base_vpm, "post_vpm": post_vpm}, val, idx, steps, seed)
    m = latent_metrics(preds, x0)
    m["l1_change"] = paired_bootstrap_diff(m["base"]["l1_per_sample"], m["post_vpm"]["l1_per_sample"])
    m["cos_change"] = paired_bootstrap_diff(m["base"]["cos_per_sample"], m["post_vpm"]["cos_per_sample"])
    if base_vpm.vae is not None and videos > 0:
        named = {"base": preds["base"], "post-trained": preds["post_vpm"]}
        write_heldout_videos(base_vpm.vae, named, x0, videos, video_dir)
    return m


def heldout_actions(policies: dict[str, Any], cache: tuple[Path, Path], n: int, seed: int) -> dict[str, Any]:
    """Is the action head the bottleneck? Sampled chunks vs the expert's, against the mean-action guess."""
    from vampo.data.latents import LatentDataset
    from vampo.pipeline.train_agm import heldout_action_mse

    val, train = LatentDataset(cache[1]), LatentDataset(cache[0])
    idx = list(range(min(n, len(val))))
    mean = torch.stack([torch.as_tensor(train[i]["actions"]) for i in range(len(train))]).float().mean(0)
    target = torch.stack([torch.as_tensor(val[i]["actions"]) for i in idx]).float()  # (N, K, 7)
    mse = {name: heldout_action_mse(p, val, idx, seed) for name, p in policies.items()}
    return {"action_mse": mse, "mean_action_mse": float(((target - mean) ** 2).mean())}


# ---- the demo -------------------------------------------------------------------------------------------------


class StageTimer:
    """`timed(name, fn, *args)` runs one stage, logging its wall time to the run's metrics.jsonl."""

    def __init__(self, run: RunFolder):
        self.run, self.walls, self.t0 = run, {}, time.time()

    def __call__(self, name: str, fn: Any, *args: Any) -> Any:
        t = time.time()
        log.info("demo: %s", name)
        res = fn(*args)
        self.walls[name] = round(time.time() - t, 1)
        self.run.log(len(self.walls), stage=name, wall_s=self.walls[name])
        return res

    def total(self) -> float:
        return round(time.time() - self.t0, 1)


def _benchmark(cfg: DemoConfig, results: dict[str, dict[str, Any]]) -> str:
    base, ev = results["base"], cfg.evaluate.env
    if base["metric"] == "chains":
        scenes = list(getattr(ev, "scenes", []))
        plural = "s" if len(scenes) > 1 else ""
        where = f"scene{plural} {'/'.join(scenes)}" if scenes else base.get("benchmark", cfg.env)
        return f"vampo {cfg.env} (CALVIN protocol), {where}"
    return (f"{cfg.env} ({len(base['tasks'])} tasks × {base['episodes_per_task']} seeded episodes, "
            f"{base['max_steps']} steps)")  # fmt: skip


def _protocol(cfg: DemoConfig, results: dict[str, dict[str, Any]]) -> str:
    """One line for the report: which tasks, which scenes each part used, how the rows are scored."""
    ev, train = cfg.evaluate.env, cfg.train_data
    parts = []
    if getattr(ev, "suite", None):
        parts.append(f"suite `{ev.suite}`")
    if getattr(train, "scenes", None) and cfg.data is None:
        parts.append(f"post-training data: {train.episodes} episodes of scenes {'/'.join(train.scenes)}")
    if results["base"]["metric"] == "chains":
        scenes = list(getattr(ev, "scenes", []))
        seen = set(scenes) <= set(getattr(train, "scenes", []) or [])
        where = (f" on scene{'s' if len(scenes) > 1 else ''} {'/'.join(scenes)} "
                 f"({'' if seen else 'not '}in the post-training data)") if scenes else ""  # fmt: skip
        parts.append(f"evaluation: {results['base']['num_chains']} chains of {results['base']['chain_len']}{where}")
    if cfg.evaluate.execute:
        parts.append(f"{cfg.evaluate.execute} actions of each chunk executed before re-planning")
    return "; ".join(parts)


def demo(cfg: DemoConfig, out: str | Path) -> dict[str, Any]:
    """Run (or resume) the demo into `out`; returns report.json's content."""
    from vampo.data.text import SentenceEncoder
    from vampo.models.policy import VideoActionPolicy
    from vampo.models.vpm import VideoPredictionModel

    check_config(cfg)
    out = Path(out)
    with RunFolder(out, STAGE, cfg, resume=True, exempt=BOOKKEEPING) as run, torch_threads(cfg.threads):
        resumed = run.resumed
        timed = StageTimer(run)
        encoder = SentenceEncoder()  # one instance for the instructions of data and evaluation
        data = timed("data", data_stage, cfg, out, encoder)
        cache = timed("encode", encode_stage, cfg, data, encoding_vpm(cfg), out)
        base_dir = timed("base", base_stage, cfg, cache, out)
        post_dir = timed("post_train", post_train_stage, cfg.post_train, _vpm_of(base_dir), cache, out / "post_train")
        agm_dir = timed("train_agm", train_agm_stage, cfg.train_agm, post_dir, base_dir, cache, out / "agm")
        if cfg.control:  # the same recipe, data and seed on the base VPM's features
            control_dir = timed("train_agm_control", train_agm_stage, cfg.train_agm, _vpm_of(base_dir), base_dir,
                                cache, out / "agm_control")  # fmt: skip

        base = VideoActionPolicy.from_pretrained(base_dir).eval()
        post_vpm = VideoPredictionModel.from_pretrained(post_dir).eval()
        policies = {
            "base": base,
            "post_vpm": VideoActionPolicy.from_pretrained(base_dir, vpm=post_vpm).eval(),
            "post_vpm_post_agm": VideoActionPolicy.from_pretrained(agm_dir).eval(),
        }
        if cfg.control:
            policies[CONTROL] = VideoActionPolicy.from_pretrained(control_dir).eval()
        lat = timed("latent_metrics", heldout_visual, base.vpm, post_vpm, cache[1], cfg.heldout, cfg.latent_steps,
                    cfg.seed, cfg.videos, out / "videos")  # fmt: skip
        act = timed("action_mse", heldout_actions, policies, cache, cfg.heldout, cfg.seed)
        results = {name: timed(f"evaluate_{name}", evaluate_stage, cfg, name, p, encoder, out)
                   for name, p in policies.items()}  # fmt: skip
        long = {name: timed(f"evaluate_{name}_L{cfg.long_chains}", evaluate_stage, cfg, name, p, encoder, out,
                            cfg.long_chains) for name, p in policies.items()} if cfg.long_chains else {}  # fmt: skip
        er = timed("analyze_er", er_stage, cfg, policies, encoder, cache, out) if cfg.er.states > 0 else {}

        base_label = {"shipped": "the shipped tiny policy", "shipped:tiny": "the shipped tiny policy",
                      "shipped:suite": "the shipped suite policy (the tiny VPM, the demo suite's head)",
                      "build": f"built here ({cfg.env} clips: VPM fine-tuned from {cfg.init_vpm}, a fresh AGM)",
                      }.get(cfg.base, cfg.base)  # fmt: skip
        report = build_report(_benchmark(cfg, results), base_label, results, lat, act, er, cfg.latent_steps,
                              timed.walls, out, long)  # fmt: skip
        report["protocol"] = _protocol(cfg, results)
        report["wall_s"] = timed.total()
        report["resumed"] = resumed  # True: finished stages were skipped, so the wall times are this invocation's
        (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
        write_report_md(report, out)
        run.log(len(timed.walls) + 1, stage="report", total_wall_s=report["wall_s"])
        run.finish()
    return report
