"""`vampo demo`: the whole method of DESIGN.md §1 on the built-in benchmark, ending in the paper's Table 1 rows.

    data (scripted experts) → latent cache → base policy (shipped) → GRPO post-training of the VPM
      → AGM retrained on the post-trained VPM's first-step features → evaluate three variants → report

Rows (DESIGN.md §8): `base`; `post_vpm` (post-trained VPM + the original AGM); `post_vpm_post_agm` (post-trained
VPM + the retrained AGM). Every row is evaluated on the same chains with the same policy noise, and the two
VPMs are compared on the same held-out windows from the same x_T. The run folder holds one sub-folder per
stage; a re-run with the same --out skips finished stages and resumes interrupted ones.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from vampo.data.generate import GenerateConfig
from vampo.pipeline.analyze import AnalyzeERConfig
from vampo.pipeline.encode import EncodeConfig
from vampo.pipeline.evaluate import EvaluateConfig
from vampo.pipeline.post_train import PostTrainConfig
from vampo.pipeline.train_agm import TrainAGMConfig
from vampo.runlog import RunLog

log = logging.getLogger(__name__)

STAGE = "demo"
ROWS = ("base", "post_vpm", "post_vpm_post_agm")


@dataclass
class DemoConfig:
    """`vampo demo`: the base policy, the data, and one config per stage (their presets' fields)."""

    # The base video action policy: "shipped" (the packaged tiny policy) or a VideoActionPolicy folder.
    base: str = "shipped"
    # A CALVIN-layout root holding training/ and validation/; None = record both with the built-in experts.
    data: str | None = None
    # Demonstrations to post-train on: the shipped VPM's own 48 episodes, seed 0 (its AGM saw a 1000-episode split).
    train_data: GenerateConfig = field(default_factory=lambda: GenerateConfig(episodes=48, seed=0))
    # Held-out demonstrations for the latent metrics (another seed, same scenes A–C).
    val_data: GenerateConfig = field(default_factory=lambda: GenerateConfig(split="validation", episodes=8, seed=1))
    # Windows of the latent cache: the base VPM's clip (8 frames, 4 steps apart) and the AGM's chunk.
    encode: EncodeConfig = field(default_factory=lambda: EncodeConfig(num_frames=8, frame_stride=4, every=8))
    # Subsampling of the validation windows (its own `every`/`limit`; the rest as `encode`).
    val_every: int = 8
    val_limit: int = 0
    # GRPO on the base VPM (policy/latents/heldout_latents are filled in by the demo).
    post_train: PostTrainConfig = field(default_factory=PostTrainConfig)
    # The AGM retrain on post-trained features (vpm/latents/init are filled in by the demo).
    train_agm: TrainAGMConfig = field(default_factory=TrainAGMConfig)
    # Closed-loop evaluation of every row (policy is filled in by the demo).
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)
    # Effective rank of ∂a/∂v per row (policies are filled in by the demo); states=0 skips it.
    er: AnalyzeERConfig = field(default_factory=AnalyzeERConfig)
    # Held-out windows for latent L1/cos (the first N of the validation cache) and the ODE steps predicting them.
    heldout: int = 32
    latent_steps: int = 10
    # Seed of the held-out x_T (both VPMs start from the same noise).
    seed: int = 0
    # Held-out clips decoded side by side (expert | base | post-trained) into videos/.
    videos: int = 3
    # torch CPU threads for the stages that do not set their own.
    cpu_threads: int = 2


# ---- stages ----------------------------------------------------------------------------------------------------


def _data(cfg: DemoConfig, out: Path) -> Path:
    if cfg.data is not None:
        return given_data(cfg.data)
    from vampo.data.generate import generate_split

    root = out / "data"
    for gen in (cfg.train_data, cfg.val_data):
        if not (root / gen.split / "ep_start_end_ids.npy").is_file():
            shutil.rmtree(root / gen.split, ignore_errors=True)  # a torn split from an interrupted run
            generate_split(root, gen)
    return root


def given_data(data: str) -> Path:
    """The `data` root a user gave, checked: it must hold CALVIN-layout training/ and validation/ splits."""
    root = Path(data)
    for split in ("training", "validation"):
        if not (root / split / "ep_start_end_ids.npy").is_file():
            raise FileNotFoundError(f"demo config key 'data': {root / split} is not a CALVIN-layout split")
    return root


def encode_stage(
    enc: EncodeConfig, val_every: int, val_limit: int, data: Path, vae: Path, out: Path
) -> tuple[Path, Path]:
    """Latent caches out/cache/{train,val} of both splits; the validation one subsampled by its own every/limit."""
    from vampo.pipeline.encode import encode

    train = encode(replace(enc, data=str(data / "training"), vae=str(vae)), out / "cache" / "train", resume=True)
    val_cfg = replace(enc, data=str(data / "validation"), vae=str(vae), every=val_every, limit=val_limit)
    val = encode(val_cfg, out / "cache" / "val", resume=True)
    return train, val


def post_train_stage(pt: PostTrainConfig, vpm_dir: Path, cache: tuple[Path, Path], run: Path) -> Path:
    """GRPO on `vpm_dir` with the demo's caches into `run` (skipped when done, resumed when interrupted)."""
    from vampo.pipeline.post_train import post_train

    if not (run / "summary.json").is_file():
        pt = replace(pt, policy=str(vpm_dir), latents=str(cache[0]), heldout_latents=str(cache[1]))
        post_train(pt, run, resume=(run / "checkpoint").exists())
    return run / "policy"


def train_agm_stage(ta: TrainAGMConfig, vpm: Path, init: Path | None, cache: tuple[Path, Path], run: Path) -> Path:
    """Video Former + AGM on `vpm`'s features (from `init`'s heads, or fresh) into `run` (skipped / resumed)."""
    from vampo.pipeline.train_agm import train_agm

    if not (run / "policy" / "vampo_policy.json").is_file():
        ta = replace(ta, vpm=str(vpm), latents=str(cache[0]), heldout_latents=str(cache[1]),
                     init=None if init is None else str(init))  # fmt: skip
        train_agm(ta, run, resume=(run / "checkpoint").exists())
    return run / "policy"


def _evaluate(cfg: DemoConfig, name: str, policy: Any, encoder: Any, out: Path) -> dict[str, Any]:
    from vampo.pipeline.evaluate import evaluate

    run = out / "eval" / name
    if (run / "results.json").is_file():
        return json.loads((run / "results.json").read_text())
    return evaluate(replace(cfg.evaluate, policy=name), run, policy=policy, encoder=encoder)


# ---- held-out visual dynamics ----------------------------------------------------------------------------------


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


# ---- the demo --------------------------------------------------------------------------------------------------


def _base_dir(base: str) -> Path:
    from vampo.models.assets import shipped_policy_dir

    path = shipped_policy_dir() if base == "shipped" else Path(base)
    if not (path / "vampo_policy.json").is_file():
        raise FileNotFoundError(f"demo config key 'base': {path} is not a policy folder (no vampo_policy.json)")
    return path


class StageTimer:
    """`timed(name, fn, *args)` runs one stage, logging its wall time to the run's metrics.jsonl."""

    def __init__(self, runlog: RunLog):
        self.runlog, self.walls, self.t0 = runlog, {}, time.time()

    def __call__(self, name: str, fn: Any, *args: Any) -> Any:
        t = time.time()
        log.info("demo: %s", name)
        res = fn(*args)
        self.walls[name] = round(time.time() - t, 1)
        self.runlog.log(len(self.walls), stage=name, wall_s=self.walls[name])
        return res

    def total(self) -> float:
        return round(time.time() - self.t0, 1)

    def close(self, total_wall_s: float) -> None:
        self.runlog.log(len(self.walls) + 1, stage="report", total_wall_s=total_wall_s)
        self.runlog.close()


def demo(cfg: DemoConfig, out: str | Path) -> dict[str, Any]:
    """Run (or resume) the demo into `out`; returns report.json's content."""
    from vampo.data.text import SentenceEncoder
    from vampo.models.policy import VideoActionPolicy
    from vampo.models.vpm import VideoPredictionModel
    from vampo.pipeline.analyze import analyze_er

    out = Path(out)
    if cfg.cpu_threads < 1:
        raise ValueError(f"demo config key 'cpu_threads' must be >= 1, got {cfg.cpu_threads}")
    torch.set_num_threads(cfg.cpu_threads)
    resumed = any((out / d).exists() for d in ("post_train", "agm", "eval"))
    timed = StageTimer(RunLog(out, cfg))

    base_dir = _base_dir(cfg.base)
    data = timed("data", _data, cfg, out)
    cache = timed("encode", encode_stage, cfg.encode, cfg.val_every, cfg.val_limit, data, base_dir / "vpm", out)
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
    encoder = SentenceEncoder()
    results = {name: timed(f"evaluate_{name}", _evaluate, cfg, name, p, encoder, out) for name, p in policies.items()}
    er: dict[str, Any] = {}
    if cfg.er.states > 0:
        er_path = out / "er" / "er.json"
        er = (json.loads(er_path.read_text()) if er_path.is_file()
              else timed("analyze_er", analyze_er, cfg.er, out / "er", policies, encoder))  # fmt: skip

    report = build_report(cfg, results, lat, er, timed.walls, out)
    for row in report["rows"]:
        row["action_mse"] = act["action_mse"][row["name"]]
    report["mean_action_mse"] = act["mean_action_mse"]
    report["wall_s"] = timed.total()
    report["resumed"] = resumed  # True: finished stages were skipped, so the wall times are this invocation's
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    write_report_md(report, out)
    timed.close(report["wall_s"])
    return report


def _paired_chains(a: dict[str, Any], b: dict[str, Any]) -> dict[str, float]:
    """Avg Len of `b` − `a` on the same chains (tasks completed per chain, paired), with a bootstrap interval."""
    from vampo.eval.protocol import paired_bootstrap_diff

    return paired_bootstrap_diff([c["completed"] for c in a["chains"]], [c["completed"] for c in b["chains"]])


VPM_OF = {"base": "base", "post_vpm": "post_vpm", "post_vpm_post_agm": "post_vpm"}  # row → its VPM's metrics


def row_identity(name: str, lat: dict[str, Any]) -> dict[str, Any]:
    """The part of a report row every benchmark shares: which VPM and AGM it is, and that VPM's latent metrics."""
    return {
        "name": name,
        "vpm": "post-trained" if VPM_OF[name] != "base" else "base",
        "agm": "retrained on post-trained features" if name == "post_vpm_post_agm" else "base",
        "latent_l1": lat[VPM_OF[name]]["l1"],
        "latent_cos": lat[VPM_OF[name]]["cos"],
    }


def latent_summary(lat: dict[str, Any]) -> dict[str, Any]:
    """Report-level latent entries: copy-first-frame baseline, paired changes, number of held-out windows."""
    return {
        "copy_first_frame": {"latent_l1": lat["copy_first_frame"]["l1"], "latent_cos": lat["copy_first_frame"]["cos"]},
        "latent_l1_change": lat["l1_change"],
        "latent_cos_change": lat["cos_change"],
        "heldout_windows": len(lat["base"]["l1_per_sample"]),
    }


def build_report(
    cfg: DemoConfig,
    results: dict[str, dict[str, Any]],
    lat: dict[str, Any],
    er: dict[str, Any],
    walls: dict[str, float],
    out: Path,
) -> dict[str, Any]:
    """report.json (DESIGN.md §8): one row per variant, plus the comparisons and where the pictures are."""
    rows = []
    for name in ROWS:
        r = results[name]
        row = {
            **row_identity(name, lat),
            "success_in_a_row": r["success_in_a_row"],
            "avg_len": r["avg_len"],
            "avg_len_ci95": r["avg_len_ci95"],
            "num_chains": r["num_chains"],
            "per_task_success": {t: v["success_rate"] for t, v in r["per_task"].items()},
        }
        if name in er:
            row.update(avg_er=er[name]["avg_er"], avg_err=er[name]["avg_err"],
                       avg_entropy_er=er[name].get("avg_entropy_er"))  # fmt: skip
        rows.append(row)
    return {
        "benchmark": "vampo tabletop (CALVIN protocol), scene " + "".join(cfg.evaluate.scenes),
        "rows": rows,
        **latent_summary(lat),
        "avg_len_change": {
            "post_vpm": _paired_chains(results["base"], results["post_vpm"]),
            "post_vpm_post_agm": _paired_chains(results["base"], results["post_vpm_post_agm"]),
        },
        "latent_steps": cfg.latent_steps,
        "stage_wall_s": walls,
        "files": _plots(results, lat, er, out),
    }


# ---- report.md -------------------------------------------------------------------------------------------------


def plot_latent_l1(lat: dict[str, Any], out: Path, color: str = "#1f77b4") -> str:
    """latent_l1.png: held-out L1 per window, base vs post-trained (points below the diagonal improved)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a, b = np.asarray(lat["base"]["l1_per_sample"]), np.asarray(lat["post_vpm"]["l1_per_sample"])
    fig, ax = plt.subplots(figsize=(4, 4))
    ax.scatter(a, b, s=14, color=color)
    lo, hi = float(min(a.min(), b.min())), float(max(a.max(), b.max()))
    ax.plot([lo, hi], [lo, hi], color="k", lw=0.8, ls="--", label="no change")
    copy = lat["copy_first_frame"]["l1"]
    ax.axhline(copy, color="#2ca02c", lw=0.8, label=f"copy first frame (mean {copy:.4f})")
    ax.set_xlabel(f"base VPM (mean {a.mean():.4f})")
    ax.set_ylabel(f"post-trained VPM (mean {b.mean():.4f})")
    ax.set_title("held-out latent L1 per window", fontsize=10)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "latent_l1.png", dpi=120)
    plt.close(fig)
    return "latent_l1.png"


def _plots(results: dict[str, dict[str, Any]], lat: dict[str, Any], er: dict[str, Any], out: Path) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files: dict[str, str] = {}
    colors = {"base": "#7f7f7f", "post_vpm": "#1f77b4", "post_vpm_post_agm": "#d62728"}

    # Success in a row per chain length (the paper's Table 1 as a picture).
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    n = len(results["base"]["success_in_a_row"])
    w = 0.8 / len(ROWS)
    for k, name in enumerate(ROWS):
        r = results[name]
        ax.bar(np.arange(1, n + 1) + (k - 1) * w, r["success_in_a_row"], w, color=colors[name],
               label=f"{name} (Avg Len {r['avg_len']:.2f})")  # fmt: skip
    ax.set_xlabel("tasks completed in a row (≥ k)")
    ax.set_ylabel("fraction of chains")
    ax.set_ylim(0, 1)
    ax.set_xticks(range(1, n + 1))
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "success_in_a_row.png", dpi=120)
    plt.close(fig)
    files["success_in_a_row"] = "success_in_a_row.png"

    # Per-task success of every row: which tasks carry the Avg Len (and which never succeed).
    tasks = sorted({t for r in results.values() for t in r["per_task"]})
    if tasks:
        fig, ax = plt.subplots(figsize=(6.5, 0.22 * len(tasks) + 1.2))
        h = 0.8 / len(ROWS)
        for k, name in enumerate(ROWS):
            pt = results[name]["per_task"]
            vals = [pt[t]["success_rate"] if t in pt else np.nan for t in tasks]
            ax.barh(np.arange(len(tasks)) + (k - 1) * h, vals, h, color=colors[name], label=name)
            for j, t in enumerate(tasks):  # successes / attempts: a full bar may be 1 of 1
                if t in pt and pt[t]["successes"] > 0:
                    ax.text(vals[j] + 0.01, j + (k - 1) * h, f"{pt[t]['successes']}/{pt[t]['attempts']}",
                            va="center", fontsize=6)  # fmt: skip
        ax.set_yticks(range(len(tasks)))
        ax.set_yticklabels(tasks, fontsize=7)
        ax.invert_yaxis()
        ax.set_xlim(0, 1.1)
        if not any(v["success_rate"] > 0 for r in results.values() for v in r["per_task"].values()):
            ax.text(0.5, 0.5, "no subtask completed by any variant", transform=ax.transAxes, ha="center",
                    va="center", color="#d62728", fontsize=11)  # fmt: skip
        ax.set_xlabel("success rate of attempted subtasks")
        ax.legend(fontsize=7, loc="lower right")
        ax.grid(axis="x", alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / "per_task_success.png", dpi=120)
        plt.close(fig)
        files["per_task_success"] = "per_task_success.png"

    files["latent_l1"] = plot_latent_l1(lat, out, colors["post_vpm"])

    for key, rel in (("grpo_reward", "post_train/reward.png"), ("grpo_heldout_l1", "post_train/heldout_l1.png"),
                     ("er_spectrum", "er/er_spectrum.png")):  # fmt: skip
        if (out / rel).is_file():
            files[key] = rel
    videos = sorted(p.relative_to(out).as_posix() for p in (out / "videos").glob("*.gif"))
    files.update({f"heldout_video_{i}": v for i, v in enumerate(videos)})
    for name in ROWS:
        gifs = sorted((out / "eval" / name / "videos").glob("*.gif"))
        if gifs:
            files[f"chain_video_{name}"] = gifs[0].relative_to(out).as_posix()
    return files


def _diagnosis(report: dict[str, Any]) -> list[str]:
    """What the numbers say about where the actions are lost (computed from the report, nothing assumed)."""
    rows = report["rows"]
    mse = ", ".join(f"`{r['name']}` {r['action_mse']:.3f}" for r in rows if "action_mse" in r)
    lines = ["", "### Where the actions stand", ""]
    if mse:
        lines.append(f"- Held-out action MSE of sampled chunks vs the expert's: {mse}; always predicting the mean "
                     f"training action scores {report['mean_action_mse']:.3f}.")  # fmt: skip
    ers = [r["avg_er"] for r in rows if r.get("avg_er") is not None]
    if ers:
        lines.append(f"- Avg ER of ∂a/∂v: {', '.join(f'{e:.2f}' for e in ers)} (ER 1 = the action chunk follows "
                     "the visual features along a single direction).")  # fmt: skip
    tasks = {t for r in rows for t, v in r["per_task_success"].items() if v > 0}
    if not tasks:
        lines.append("- No row completes any subtask (per-task table below).")
        if mse and all(r["action_mse"] >= report["mean_action_mse"] for r in rows):
            lines.append(
                "- Every AGM's action error is at or above the mean-action guess: the action head has not learnt "
                "observation-dependent actions at this scale, so better VPM features cannot show up in closed loop "
                "yet; the visual-dynamics gain above is measured on the VPM alone."
            )
    else:
        lines.append(f"- Subtasks completed by at least one row: {', '.join(sorted(tasks))}.")
    return lines


def _fmt(v: Any, digits: int = 3) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


def write_report_md(report: dict[str, Any], out: Path) -> Path:
    """report.md: the tables of report.json with the plots and videos embedded."""
    rows, files = report["rows"], report["files"]
    n = len(rows[0]["success_in_a_row"])
    lines = [f"# VAMPO demo — {report['benchmark']}", ""]
    lines += [
        "Three variants of the same video action model, evaluated on the same chains with the same noise "
        "(the paper's Table 1 rows). Latent metrics: held-out windows, ODE predictions from the same x_T, "
        "future frames only.",
        "",
        "| variant | " + " | ".join(f"{k}" for k in range(1, n + 1)) + " | Avg Len (95 % CI) | latent L1 ↓ | "
        "latent cos ↑ | Avg ER | Avg ERR |",
        "|---|" + "---|" * n + "---|---|---|---|---|",
    ]
    for r in rows:
        ci = r["avg_len_ci95"]
        sr = " | ".join(f"{x:.2f}" for x in r["success_in_a_row"])
        lines.append(
            f"| `{r['name']}` | {sr} | {r['avg_len']:.3f} [{ci[0]:.2f}, {ci[1]:.2f}] | {r['latent_l1']:.4f} | "
            f"{r['latent_cos']:.4f} | {_fmt(r.get('avg_er'), 2)} | {_fmt(r.get('avg_err'), 3)} |"
        )
    c, d = report["copy_first_frame"], report["latent_l1_change"]
    lines += [
        "",
        f"{rows[0]['num_chains']} chains of {n} subtasks. Columns 1..{n}: fraction of chains with at least k tasks "
        "completed in a row; Avg Len is their sum.",
        "",
        f"- Copy-the-first-frame baseline: latent L1 {c['latent_l1']:.4f}, cos {c['latent_cos']:.4f}.",
        f"- Post-trained − base latent L1: {d['mean_diff']:+.4f}, 95 % paired bootstrap interval "
        f"[{d['ci95_low']:+.4f}, {d['ci95_high']:+.4f}] over {report['heldout_windows']} windows.",
    ]
    for name, ch in report["avg_len_change"].items():
        lines.append(
            f"- `{name}` − `base` Avg Len: {ch['mean_diff']:+.3f}, 95 % paired interval "
            f"[{ch['ci95_low']:+.3f}, {ch['ci95_high']:+.3f}]."
        )
    lines += _diagnosis(report)
    captions = {"success_in_a_row": "Tasks completed in a row", **CAPTIONS,
                "per_task_success": "Success per task (attempted subtasks)"}  # fmt: skip
    lines += pictures_md(files, captions, "chain_video_", "Closed loop (static camera, first chain)")
    lines += ["## Per-task success", "", "| task | " + " | ".join(f"`{r['name']}`" for r in rows) + " |",
              "|---|" + "---|" * len(rows)]  # fmt: skip
    tasks = sorted({t for r in rows for t in r["per_task_success"]})
    for t in tasks:
        lines.append(f"| {t} | " + " | ".join(_fmt(r["per_task_success"].get(t), 2) for r in rows) + " |")
    lines += walls_md(report)
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


CAPTIONS = {
    "latent_l1": "Held-out latent L1 per window (below the diagonal: the post-trained VPM is closer)",
    "grpo_reward": "GRPO: mean reward per iteration",
    "grpo_heldout_l1": "GRPO: held-out latent L1 during post-training",
    "er_spectrum": "Normalised cumulative singular values of ∂a/∂v",
}


def pictures_md(files: dict[str, str], captions: dict[str, str], rollout_prefix: str, rollout_title: str) -> list[str]:
    """report.md's picture section: captioned plots, held-out clip GIFs, one closed-loop GIF per row."""
    lines = ["", "## Pictures", ""]
    for key, cap in captions.items():
        if key in files:
            lines += [f"**{cap}**", "", f"![{cap}]({files[key]})", ""]
    vids = [v for k, v in files.items() if k.startswith("heldout_video")]
    if vids:
        lines += ["**Held-out clips, decoded: expert | base | post-trained**", ""]
        lines += [f"![held-out clip {i}]({v})" for i, v in enumerate(vids)] + [""]
    rollouts = [(k.removeprefix(rollout_prefix), v) for k, v in files.items() if k.startswith(rollout_prefix)]
    if rollouts:
        lines += [f"**{rollout_title}**", ""]
        lines += [f"`{name}`: ![{name}]({v})" for name, v in rollouts] + [""]
    return lines


def walls_md(report: dict[str, Any]) -> list[str]:
    """report.md's last section: the wall time of every stage that ran in this invocation."""
    walls = report.get("stage_wall_s", {})
    note = " (this invocation; finished stages of an earlier run were skipped)" if report.get("resumed") else ""
    return ["", f"## Stage wall times (s){note}", "", " · ".join(f"{k} {v}" for k, v in walls.items()), ""]
