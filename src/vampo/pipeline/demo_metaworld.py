"""`vampo demo --env metaworld`: the whole method on MetaWorld (real MuJoCo physics, tasks nobody here wrote).

    MetaWorld experts → latent cache → base policy (built here: the shipped tabletop VPM fine-tuned on the
      MetaWorld clips + a Video Former/AGM trained on its features; or a given policy folder)
      → GRPO post-training of the VPM → AGM retrained on the post-trained features → three variants on the
      same seeded MetaWorld episodes → report

Rows as in the tabletop demo (DESIGN.md §8): `base`, `post_vpm`, `post_vpm_post_agm`. The headline is VPP's
MetaWorld number: the mean over tasks of the per-task success rate. Every row runs the same episode seeds with
the same policy noise, so row differences are paired per episode. Stages skip when done and resume when
interrupted, as in `vampo.pipeline.demo`.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vampo.data.generate import MetaWorldGenerateConfig
from vampo.models.training import LoopConfig
from vampo.pipeline.analyze import AnalyzeERConfig
from vampo.pipeline.demo import (
    CAPTIONS,
    ROWS,
    StageTimer,
    encode_stage,
    given_data,
    heldout_actions,
    heldout_visual,
    latent_summary,
    pictures_md,
    plot_latent_l1,
    post_train_stage,
    row_identity,
    train_agm_stage,
    walls_md,
)
from vampo.pipeline.encode import EncodeConfig
from vampo.pipeline.evaluate_metaworld import MetaWorldEvaluateConfig
from vampo.pipeline.post_train import PostTrainConfig
from vampo.pipeline.pretrain_vpm import PretrainVPMConfig
from vampo.pipeline.train_agm import TrainAGMConfig
from vampo.runlog import RunLog

log = logging.getLogger(__name__)

STAGE = "demo_metaworld"


@dataclass
class MetaWorldDemoConfig:
    """`vampo demo --env metaworld`: where the base policy comes from, the data, and one config per stage."""

    # "build": fine-tune `init_vpm` on the MetaWorld clips and train a Video Former + AGM on its features
    # (no MetaWorld policy is shipped); or a VideoActionPolicy folder trained on MetaWorld.
    base: str = "build"
    # The VPM the base is fine-tuned from ("shipped" = the packaged tabletop VPM, whose VAE also encodes the
    # MetaWorld frames), or a VPM folder.
    init_vpm: str = "shipped"
    # A CALVIN-layout root with training/ and validation/ MetaWorld episodes; None = record them here.
    data: str | None = None
    # Expert demonstrations (successful episodes, round-robin over the tasks) and held-out ones (another seed).
    train_data: MetaWorldGenerateConfig = field(default_factory=lambda: MetaWorldGenerateConfig(episodes=60, seed=0))
    val_data: MetaWorldGenerateConfig = field(
        default_factory=lambda: MetaWorldGenerateConfig(split="validation", episodes=10, seed=1)
    )
    # Windows of the latent cache (the tiny VPM's clip: 8 frames, 4 steps apart).
    encode: EncodeConfig = field(default_factory=lambda: EncodeConfig(num_frames=8, frame_stride=4, every=4))
    val_every: int = 4
    val_limit: int = 0
    # Base VPM: fine-tuning `init_vpm` on the MetaWorld clips (init/latents are filled in by the demo).
    pretrain_vpm: PretrainVPMConfig = field(
        default_factory=lambda: PretrainVPMConfig(loop=LoopConfig(steps=300, lr=2e-4, warmup_steps=20))
    )
    # Base AGM: a fresh Video Former + AGM on the base VPM's features. MetaWorld's experts grip with partial
    # effort, so the executed gripper action is not snapped to ±1 (docs/metaworld.md).
    base_agm: TrainAGMConfig = field(
        default_factory=lambda: TrainAGMConfig(binarize_gripper=False, loop=LoopConfig(steps=1500, lr=3e-4))
    )
    # GRPO on the base VPM (policy/latents/heldout_latents are filled in by the demo).
    post_train: PostTrainConfig = field(default_factory=PostTrainConfig)
    # The AGM retrain on post-trained features, from the base AGM's heads (vpm/latents/init filled in).
    train_agm: TrainAGMConfig = field(default_factory=lambda: TrainAGMConfig(binarize_gripper=False))
    # Seeded MetaWorld episodes of every row (policy is filled in by the demo).
    evaluate: MetaWorldEvaluateConfig = field(default_factory=lambda: MetaWorldEvaluateConfig(episodes_per_task=3))
    # Effective rank of ∂a/∂v per row, on held-out cache windows (latents filled in); states=0 skips it.
    er: AnalyzeERConfig = field(default_factory=lambda: AnalyzeERConfig(states=0))
    # Held-out windows for latent L1/cos and action MSE, and the ODE steps predicting them.
    heldout: int = 32
    latent_steps: int = 10
    # Seed of the held-out x_T (both VPMs start from the same noise).
    seed: int = 0
    # Held-out clips decoded side by side (expert | base | post-trained) into videos/.
    videos: int = 3
    # torch CPU threads for the stages that do not set their own.
    cpu_threads: int = 2


# ---- stages ----------------------------------------------------------------------------------------------------


def _data(cfg: MetaWorldDemoConfig, out: Path, encoder: Any) -> Path:
    if cfg.data is not None:
        return given_data(cfg.data)
    from vampo.data.generate import generate_metaworld_split

    root = out / "data"
    for gen in (cfg.train_data, cfg.val_data):
        if not (root / gen.split / "ep_start_end_ids.npy").is_file():
            # An interrupted split resumes at its last finished batch; a torn one is recorded again.
            generate_metaworld_split(root, replace(gen), encoder, overwrite=True, resume=True)
    return root


def _init_vpm_dir(init_vpm: str) -> Path:
    from vampo.models.assets import shipped_policy_dir

    path = shipped_policy_dir() / "vpm" if init_vpm == "shipped" else Path(init_vpm)
    if not (path / "unet").is_dir():
        raise FileNotFoundError(f"demo config key 'init_vpm': {path} is not a VPM folder (no unet/)")
    return path


def _base_vpm(cfg: MetaWorldDemoConfig, init: Path, cache: tuple[Path, Path], run: Path) -> Path:
    from vampo.pipeline.pretrain_vpm import pretrain_vpm

    if not (run / "vpm" / "unet").is_dir():
        pv = replace(cfg.pretrain_vpm, init=str(init), latents=str(cache[0]), heldout_latents=str(cache[1]))
        pretrain_vpm(pv, run, resume=(run / "checkpoint").exists())
    return run / "vpm"


def _evaluate(cfg: MetaWorldDemoConfig, name: str, policy: Any, encoder: Any, out: Path) -> dict[str, Any]:
    from vampo.pipeline.evaluate_metaworld import evaluate_metaworld

    run = out / "eval" / name
    if (run / "results.json").is_file():
        return json.loads((run / "results.json").read_text())
    return evaluate_metaworld(replace(cfg.evaluate, policy=name), run, policy=policy, encoder=encoder)


# ---- the demo --------------------------------------------------------------------------------------------------


def demo_metaworld(cfg: MetaWorldDemoConfig, out: str | Path) -> dict[str, Any]:
    """Run (or resume) the MetaWorld demo into `out`; returns report.json's content."""
    from vampo.data.text import SentenceEncoder
    from vampo.models.policy import VideoActionPolicy
    from vampo.models.vpm import VideoPredictionModel
    from vampo.pipeline.analyze import analyze_er

    out = Path(out)
    if cfg.cpu_threads < 1:
        raise ValueError(f"demo config key 'cpu_threads' must be >= 1, got {cfg.cpu_threads}")
    if cfg.base == "build":
        init = _init_vpm_dir(cfg.init_vpm)  # checked before anything runs
    else:
        base_dir = Path(cfg.base)
        if not (base_dir / "vampo_policy.json").is_file():
            raise FileNotFoundError(f"demo config key 'base': {base_dir} is not a policy folder (no vampo_policy.json)")
        init = base_dir / "vpm"
    torch.set_num_threads(cfg.cpu_threads)
    resumed = any((out / d).exists() for d in ("base", "post_train", "agm", "eval"))
    timed = StageTimer(RunLog(out, cfg))
    encoder = SentenceEncoder()  # one instance for the instructions of data and evaluation

    data = timed("data", _data, cfg, out, encoder)
    cache = timed("encode", encode_stage, cfg.encode, cfg.val_every, cfg.val_limit, data, init, out)
    if cfg.base == "build":
        base_vpm_dir = timed("base_vpm", _base_vpm, cfg, init, cache, out / "base")
        base_dir = timed("base_agm", train_agm_stage, cfg.base_agm, base_vpm_dir, None, cache, out / "base" / "agm")
    post_dir = timed("post_train", post_train_stage, cfg.post_train, base_dir / "vpm", cache, out / "post_train")
    agm_dir = timed("train_agm", train_agm_stage, cfg.train_agm, post_dir, base_dir, cache, out / "agm")

    base = VideoActionPolicy.from_pretrained(base_dir).eval()
    post_vpm = VideoPredictionModel.from_pretrained(post_dir).eval()
    policies = {
        "base": base,
        "post_vpm": VideoActionPolicy.from_pretrained(base_dir, vpm=post_vpm).eval(),
        "post_vpm_post_agm": VideoActionPolicy.from_pretrained(agm_dir).eval(),
    }
    lat = timed("latent_metrics", heldout_visual, base.vpm, post_vpm, cache[1], cfg.heldout, cfg.latent_steps,
                cfg.seed, cfg.videos, out / "videos")  # fmt: skip
    act = timed("action_mse", heldout_actions, policies, cache, cfg.heldout, cfg.seed)
    results = {name: timed(f"evaluate_{name}", _evaluate, cfg, name, p, encoder, out) for name, p in policies.items()}
    er: dict[str, Any] = {}
    if cfg.er.states > 0:
        er_path = out / "er" / "er.json"
        er_cfg = replace(cfg.er, latents=str(cache[1]))
        er = (json.loads(er_path.read_text()) if er_path.is_file()
              else timed("analyze_er", analyze_er, er_cfg, out / "er", policies, encoder))  # fmt: skip

    report = build_report(cfg, results, lat, act, er, timed.walls, out)
    report["wall_s"] = timed.total()
    report["resumed"] = resumed
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    write_report_md(report, out)
    timed.close(report["wall_s"])
    return report


def _episode_success(result: dict[str, Any]) -> list[float]:
    return [float(e["success"]) for e in result["episodes"]]


def _success_ci(result: dict[str, Any], n_boot: int = 2000) -> list[float]:
    """95 % bootstrap interval of the mean-over-tasks success, resampling each task's episodes."""
    rng = np.random.default_rng(0)
    per = [np.array([float(e["success"]) for e in result["episodes"] if e["task"] == t]) for t in result["tasks"]]
    boots = np.mean([s[rng.integers(0, s.size, size=(n_boot, s.size))].mean(axis=1) for s in per], axis=0)
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return [float(lo), float(hi)]


def build_report(
    cfg: MetaWorldDemoConfig,
    results: dict[str, dict[str, Any]],
    lat: dict[str, Any],
    act: dict[str, Any],
    er: dict[str, Any],
    walls: dict[str, float],
    out: Path,
) -> dict[str, Any]:
    """report.json: one row per variant (mean success over tasks, per-task rates, latent and action metrics)."""
    from vampo.eval.protocol import paired_bootstrap_diff

    rows = []
    for name in ROWS:
        r = results[name]
        row = {
            **row_identity(name, lat),
            "mean_success": r["mean_success"],
            "mean_success_ci95": _success_ci(r),
            "episodes": len(r["episodes"]),
            "per_task_success": {t: v["success_rate"] for t, v in r["per_task"].items()},
            "action_mse": act["action_mse"][name],
        }
        if name in er:
            row.update(avg_er=er[name]["avg_er"], avg_err=er[name]["avg_err"])
        rows.append(row)
    base_eps = _episode_success(results["base"])
    return {
        "benchmark": f"MetaWorld ({len(results['base']['tasks'])} tasks × {cfg.evaluate.episodes_per_task} seeded "
        f"episodes, {cfg.evaluate.max_steps} steps)",
        "env": "metaworld",
        "tasks": results["base"]["tasks"],
        "base": "built here (tabletop VPM fine-tuned on MetaWorld + a fresh AGM)" if cfg.base == "build" else cfg.base,
        "rows": rows,
        "mean_action_mse": act["mean_action_mse"],
        **latent_summary(lat),
        # Per-episode success, paired (same seeds, same noise); the mean difference equals the row difference
        # of mean success when every task has the same number of episodes.
        "success_change": {n: paired_bootstrap_diff(base_eps, _episode_success(results[n])) for n in ROWS[1:]},
        "latent_steps": cfg.latent_steps,
        "stage_wall_s": walls,
        "files": _plots(results, lat, out),
    }


# ---- report.md -------------------------------------------------------------------------------------------------


def _plots(results: dict[str, dict[str, Any]], lat: dict[str, Any], out: Path) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"base": "#7f7f7f", "post_vpm": "#1f77b4", "post_vpm_post_agm": "#d62728"}
    tasks = results["base"]["tasks"]
    fig, ax = plt.subplots(figsize=(6.5, 0.28 * len(tasks) + 1.3))
    h = 0.8 / len(ROWS)
    for k, name in enumerate(ROWS):
        r = results[name]
        vals = [r["per_task"][t]["success_rate"] for t in tasks]
        ax.barh(np.arange(len(tasks)) + (k - 1) * h, vals, h, color=colors[name],
                label=f"{name} (mean {r['mean_success']:.2f})")  # fmt: skip
    ax.set_yticks(range(len(tasks)))
    ax.set_yticklabels(tasks, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlim(0, 1)
    ax.set_xlabel(f"success rate ({results['base']['episodes_per_task']} seeded episodes per task)")
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "per_task_success.png", dpi=120)
    plt.close(fig)
    files = {"per_task_success": "per_task_success.png", "latent_l1": plot_latent_l1(lat, out, colors["post_vpm"])}
    for key, rel in (("grpo_reward", "post_train/reward.png"), ("grpo_heldout_l1", "post_train/heldout_l1.png"),
                     ("er_spectrum", "er/er_spectrum.png")):  # fmt: skip
        if (out / rel).is_file():
            files[key] = rel
    videos = sorted(p.relative_to(out).as_posix() for p in (out / "videos").glob("*.gif"))
    files.update({f"heldout_video_{i}": v for i, v in enumerate(videos)})
    for name in ROWS:
        gifs = sorted((out / "eval" / name / "videos").glob("*.gif"))
        if gifs:
            files[f"episode_video_{name}"] = gifs[0].relative_to(out).as_posix()
    return files


def _f(v: Any, digits: int = 3) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


def write_report_md(report: dict[str, Any], out: Path) -> Path:
    """report.md: the tables of report.json with the plots and videos embedded."""
    rows, files = report["rows"], report["files"]
    lines = [f"# VAMPO demo — {report['benchmark']}", "", f"Base policy: {report['base']}.", ""]
    lines += [
        "Three variants of the same video action model on the same seeded episodes with the same policy noise. "
        "Mean success = mean over tasks of the per-task success rate (VPP's MetaWorld table). Latent metrics: "
        "held-out windows, ODE predictions from the same x_T, future frames only.",
        "",
        "| variant | mean success (95 % CI) | latent L1 ↓ | latent cos ↑ | action MSE ↓ | Avg ER |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        ci = r["mean_success_ci95"]
        lines.append(
            f"| `{r['name']}` | {r['mean_success']:.3f} [{ci[0]:.2f}, {ci[1]:.2f}] | {r['latent_l1']:.4f} | "
            f"{r['latent_cos']:.4f} | {r['action_mse']:.3f} | {_f(r.get('avg_er'), 2)} |"
        )
    c, d = report["copy_first_frame"], report["latent_l1_change"]
    lines += [
        "",
        f"- Copy-the-first-frame baseline: latent L1 {c['latent_l1']:.4f}, cos {c['latent_cos']:.4f}.",
        f"- Post-trained − base latent L1: {d['mean_diff']:+.4f}, 95 % paired bootstrap interval "
        f"[{d['ci95_low']:+.4f}, {d['ci95_high']:+.4f}] over {report['heldout_windows']} windows.",
        f"- Always predicting the mean training action: action MSE {report['mean_action_mse']:.3f}.",
    ]
    for name, ch in report["success_change"].items():
        lines.append(
            f"- `{name}` − `base` success per episode: {ch['mean_diff']:+.3f}, 95 % paired interval "
            f"[{ch['ci95_low']:+.3f}, {ch['ci95_high']:+.3f}] over {rows[0]['episodes']} episodes."
        )
    lines += ["", "## Per-task success", "", "| task | " + " | ".join(f"`{r['name']}`" for r in rows) + " |",
              "|---|" + "---|" * len(rows)]  # fmt: skip
    for t in report["tasks"]:
        lines.append(f"| {t} | " + " | ".join(_f(r["per_task_success"].get(t), 2) for r in rows) + " |")
    lines += pictures_md(files, {"per_task_success": "Success per task", **CAPTIONS}, "episode_video_",
                         "Closed loop (static camera, first episode)")  # fmt: skip
    lines += walls_md(report)
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
