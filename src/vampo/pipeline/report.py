"""Reports and plots: the demo's report.json (docs/design.md §8) and report.md for every environment, and the
pictures the stages draw (GRPO curves, the ∂a/∂v spectrum).

One row per model variant (`base`, `post_vpm`, `post_vpm_post_agm`, and with the demo's `control` the retrain
control `post_agm`), each evaluated on the same chains or episodes with the same policy noise, so row differences
are paired. The headline follows the environment's metric: CALVIN's
success in a row and Avg Len for chain benchmarks, the mean over tasks of the per-task success for episode ones.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

ROWS = ("base", "post_vpm", "post_vpm_post_agm")  # the paper's Table 1
# The retrain control: the same AGM retrain on the base VPM's features. A retrain moves the head by itself (a random
# 0.3 % change of its weights moves Avg Len by a quarter of a subtask, docs/results.md), so `post_vpm_post_agm` is
# read against this row as well as against `base`.
CONTROL = "post_agm"
VPM_OF = {"base": "base", "post_vpm": "post_vpm", "post_vpm_post_agm": "post_vpm", CONTROL: "base"}  # → its VPM
AGM_OF = {"base": "base", "post_vpm": "base", "post_vpm_post_agm": "retrained on post-trained features",
          CONTROL: "retrained on base features"}  # fmt: skip
COLORS = {"base": "#7f7f7f", "post_vpm": "#1f77b4", "post_vpm_post_agm": "#d62728", CONTROL: "#ff7f0e"}
CAPTIONS = {
    "success_in_a_row": "Tasks completed in a row",
    "latent_l1": "Held-out latent L1 per window (below the diagonal: the post-trained VPM is closer)",
    "grpo_reward": "GRPO: mean reward per iteration",
    "grpo_heldout_l1": "GRPO: held-out latent L1 during post-training",
    "er_spectrum": "Normalised cumulative singular values of ∂a/∂v",
    "per_task_success": "Success per task (attempted subtasks)",
}


def row_names(results: dict[str, Any]) -> list[str]:
    """The rows present, in table order: the paper's three, then the control when it ran."""
    return [n for n in (*ROWS, CONTROL) if n in results]


def _offset(k: int, m: int, width: float) -> float:
    """Centre of bar k of m side by side in a group."""
    return (k - (m - 1) / 2) * width


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# ---- report.json ----------------------------------------------------------------------------------------------


def _units(result: dict[str, Any]) -> list[float]:
    """Per chain: subtasks completed; per episode: 1 for a success (what paired differences are taken over)."""
    if result["metric"] == "chains":
        return [float(c["completed"]) for c in result["chains"]]
    return [float(e["success"]) for e in result["episodes"]]


def _success_ci(result: dict[str, Any], n_boot: int = 2000) -> list[float]:
    """95 % bootstrap interval of the mean-over-tasks success, resampling each task's episodes."""
    rng = np.random.default_rng(0)
    per = [np.array([float(e["success"]) for e in result["episodes"] if e["task"] == t]) for t in result["tasks"]]
    boots = np.mean([s[rng.integers(0, s.size, size=(n_boot, s.size))].mean(axis=1) for s in per], axis=0)
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return [float(lo), float(hi)]


def build_report(benchmark: str, base: str, results: dict[str, dict[str, Any]], lat: dict[str, Any],
                 act: dict[str, Any], er: dict[str, Any], latent_steps: int, walls: dict[str, float],
                 out: Path, long: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:  # fmt: skip
    """report.json's content: one row per variant, plus the paired comparisons and where the pictures are.

    `long`: the rows' results on longer chains (L-CALVIN), reported beside the main table with their own paired
    Avg Len changes."""
    from vampo.eval.protocol import paired_bootstrap_diff

    metric = results["base"]["metric"]
    names = row_names(results)
    rows = []
    for name in names:
        r = results[name]
        row: dict[str, Any] = {
            "name": name,
            "vpm": "post-trained" if VPM_OF[name] != "base" else "base",
            "agm": AGM_OF[name],
            "latent_l1": lat[VPM_OF[name]]["l1"],
            "latent_cos": lat[VPM_OF[name]]["cos"],
        }
        if metric == "chains":
            row.update(success_in_a_row=r["success_in_a_row"], avg_len=r["avg_len"], avg_len_ci95=r["avg_len_ci95"],
                       num_chains=r["num_chains"])  # fmt: skip
        else:
            row.update(mean_success=r["mean_success"], mean_success_ci95=_success_ci(r), episodes=len(r["episodes"]))
        row["per_task_success"] = {t: v["success_rate"] for t, v in r["per_task"].items()}
        row["action_mse"] = act["action_mse"][name]
        if name in er:
            row.update(avg_er=er[name]["avg_er"], avg_err=er[name]["avg_err"],
                       avg_entropy_er=er[name].get("avg_entropy_er"))  # fmt: skip
        rows.append(row)
    change = {n: paired_bootstrap_diff(_units(results["base"]), _units(results[n])) for n in names[1:]}
    report: dict[str, Any] = {
        "benchmark": benchmark,
        "env": results["base"]["env"],
        "metric": metric,
        "base": base,
        "rows": rows,
        "copy_first_frame": {"latent_l1": lat["copy_first_frame"]["l1"], "latent_cos": lat["copy_first_frame"]["cos"]},
        "latent_l1_change": lat["l1_change"],
        "latent_cos_change": lat["cos_change"],
        "heldout_windows": len(lat["base"]["l1_per_sample"]),
        "mean_action_mse": act["mean_action_mse"],
        # Paired over the same chains (tasks completed) or episodes (success): Avg Len or per-episode success.
        ("avg_len_change" if metric == "chains" else "success_change"): change,
        "latent_steps": latent_steps,
        "stage_wall_s": walls,
    }
    if CONTROL in results:  # what post-training adds beyond the retrain itself, paired the same way
        report["change_over_control"] = paired_bootstrap_diff(_units(results[CONTROL]),
                                                              _units(results["post_vpm_post_agm"]))  # fmt: skip
    if metric == "episodes":
        report["tasks"] = results["base"]["tasks"]
    if long:
        report["long_chains"] = {
            "chain_len": long["base"]["chain_len"],
            "rows": [{"name": n, "success_in_a_row": long[n]["success_in_a_row"], "avg_len": long[n]["avg_len"],
                      "avg_len_ci95": long[n]["avg_len_ci95"], "num_chains": long[n]["num_chains"]} for n in names],
            "avg_len_change": {n: paired_bootstrap_diff(_units(long["base"]), _units(long[n])) for n in names[1:]},
        }  # fmt: skip
        if CONTROL in long:
            report["long_chains"]["change_over_control"] = paired_bootstrap_diff(
                _units(long[CONTROL]), _units(long["post_vpm_post_agm"]))  # fmt: skip
    report["files"] = plots(results, lat, out)
    return report


# ---- plots ----------------------------------------------------------------------------------------------------


def plot_curve(rows: list[dict[str, Any]], key: str, ylabel: str, path: Path, xlabel: str = "GRPO iteration") -> None:
    """One metric of a run's metrics.jsonl rows against their step (nothing drawn when no row has it)."""
    pts = [(r["step"], r[key]) for r in rows if isinstance(r.get(key), int | float)]
    if not pts:
        return
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o" if len(pts) < 30 else None)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_spectrum(results: dict[str, dict[str, Any]], path: Path) -> None:
    """Normalised cumulative singular-value curve per policy (the paper's SVD plot), with a flat-spectrum line."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for name, r in results.items():
        curve = r["cumulative_spectrum"]
        ax.plot(np.arange(1, len(curve) + 1), curve, label=f"{name} (Avg ER {r['avg_er']:.2f})")
    k = int(max(len(r["cumulative_spectrum"]) for r in results.values()))
    er_max = max(r["er_max"] for r in results.values())
    ks = np.arange(1, k + 1)
    ax.plot(ks, np.minimum(ks / er_max, 1.0), ls="--", c="grey", lw=1, label="equal singular values")
    ax.set_xlabel("singular-value index k")
    ax.set_ylabel(r"$\Sigma_{i\leq k}\,\sigma_i\ /\ \Sigma_i\,\sigma_i$")
    ers = ", ".join(f"{n} {r['avg_er']:.2f}" for n, r in results.items())
    n_states = next(iter(results.values()))["states"]
    ax.set_title(f"Cumulative singular values of J = ∂a/∂v ({n_states} states)\nAvg ER: {ers}", fontsize=10)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_latent_l1(lat: dict[str, Any], out: Path, color: str = COLORS["post_vpm"]) -> str:
    """latent_l1.png: held-out L1 per window, base vs post-trained (points below the diagonal improved)."""
    plt = _plt()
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


def _plot_success_in_a_row(results: dict[str, dict[str, Any]], out: Path) -> str:
    """success_in_a_row.png: the paper's Table 1 as a picture."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    n, names = len(results["base"]["success_in_a_row"]), row_names(results)
    w = 0.8 / len(names)
    for k, name in enumerate(names):
        r = results[name]
        ax.bar(np.arange(1, n + 1) + _offset(k, len(names), w), r["success_in_a_row"], w, color=COLORS[name],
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
    return "success_in_a_row.png"


def _plot_per_task(results: dict[str, dict[str, Any]], out: Path) -> str | None:
    """per_task_success.png: which tasks carry the headline (successes/attempts beside each bar)."""
    plt = _plt()
    tasks = sorted({t for r in results.values() for t in r["per_task"]})
    if not tasks:
        return None
    names = row_names(results)
    fig, ax = plt.subplots(figsize=(6.5, 0.075 * len(names) * len(tasks) + 1.5))
    h = 0.8 / len(names)
    for k, name in enumerate(names):
        pt = results[name]["per_task"]
        vals = [pt[t]["success_rate"] if t in pt else np.nan for t in tasks]
        headline = results[name].get("avg_len", results[name].get("mean_success"))
        ax.barh(np.arange(len(tasks)) + _offset(k, len(names), h), vals, h, color=COLORS[name],
                label=f"{name} ({headline:.2f})")  # fmt: skip
        for j, t in enumerate(tasks):  # successes / attempts: a full bar may be 1 of 1
            if t in pt and pt[t]["successes"] > 0:
                ax.text(vals[j] + 0.01, j + _offset(k, len(names), h), f"{pt[t]['successes']}/{pt[t]['attempts']}",
                        va="center", fontsize=6)  # fmt: skip
    ax.set_yticks(range(len(tasks)))
    ax.set_yticklabels(tasks, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlim(0, 1.1)
    if not any(v["success_rate"] > 0 for r in results.values() for v in r["per_task"].values()):
        ax.text(0.5, 0.5, "no task completed by any variant", transform=ax.transAxes, ha="center", va="center",
                color="#d62728", fontsize=11)  # fmt: skip
    ax.set_xlabel("success rate of attempted (sub)tasks")
    # above the axes: inside, it covers the bars of whichever task sits in its corner
    ax.legend(fontsize=7, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=len(names), frameon=False)
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "per_task_success.png", dpi=120)
    plt.close(fig)
    return "per_task_success.png"


def plots(results: dict[str, dict[str, Any]], lat: dict[str, Any], out: Path) -> dict[str, str]:
    """Every picture of the report (key → path relative to `out`), drawn or found."""
    files: dict[str, str] = {}
    if results["base"]["metric"] == "chains":
        files["success_in_a_row"] = _plot_success_in_a_row(results, out)
    per_task = _plot_per_task(results, out)
    if per_task:
        files["per_task_success"] = per_task
    files["latent_l1"] = plot_latent_l1(lat, out)
    for key, rel in (("grpo_reward", "post_train/reward.png"), ("grpo_heldout_l1", "post_train/heldout_l1.png"),
                     ("er_spectrum", "er/er_spectrum.png")):  # fmt: skip
        if (out / rel).is_file():
            files[key] = rel
    videos = sorted(p.relative_to(out).as_posix() for p in (out / "videos").glob("*.gif"))
    files.update({f"heldout_video_{i}": v for i, v in enumerate(videos)})
    for name in row_names(results):
        gifs = sorted((out / "eval" / name / "videos").glob("*.gif"))
        if gifs:
            files[f"rollout_video_{name}"] = gifs[0].relative_to(out).as_posix()
    return files


# ---- report.md ------------------------------------------------------------------------------------------------


def _fmt(v: Any, digits: int = 3) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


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
        lines.append("- No row completes any task (per-task table below).")
        if mse and all(r["action_mse"] >= report["mean_action_mse"] for r in rows):
            lines.append(
                "- Every AGM's action error is at or above the mean-action guess: the action head has not learnt "
                "observation-dependent actions at this scale, so better VPM features cannot show up in closed loop "
                "yet; the visual-dynamics gain above is measured on the VPM alone."
            )
    else:
        lines.append(f"- Tasks completed by at least one row: {', '.join(sorted(tasks))}.")
    return lines


def _table(report: dict[str, Any]) -> list[str]:
    rows = report["rows"]
    if report["metric"] == "chains":
        n = len(rows[0]["success_in_a_row"])
        lines = ["| variant | " + " | ".join(str(k) for k in range(1, n + 1)) + " | Avg Len (95 % CI) | latent L1 ↓ | "
                 "latent cos ↑ | Avg ER | Avg ERR |", "|---|" + "---|" * n + "---|---|---|---|---|"]  # fmt: skip
        for r in rows:
            ci = r["avg_len_ci95"]
            sr = " | ".join(f"{x:.2f}" for x in r["success_in_a_row"])
            lines.append(f"| `{r['name']}` | {sr} | {r['avg_len']:.3f} [{ci[0]:.2f}, {ci[1]:.2f}] | "
                         f"{r['latent_l1']:.4f} | {r['latent_cos']:.4f} | {_fmt(r.get('avg_er'), 2)} | "
                         f"{_fmt(r.get('avg_err'), 3)} |")  # fmt: skip
        c = report["copy_first_frame"]
        cells = ["copy the first frame (no model)", *[""] * (n + 1), f"{c['latent_l1']:.4f}", f"{c['latent_cos']:.4f}",
                 "", ""]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
        lines += ["", f"{rows[0]['num_chains']} chains of {n} subtasks. Columns 1..{n}: fraction of chains with at "
                  "least k tasks completed in a row; Avg Len is their sum."]  # fmt: skip
        return lines
    lines = ["| variant | mean success (95 % CI) | latent L1 ↓ | latent cos ↑ | action MSE ↓ | Avg ER |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        ci = r["mean_success_ci95"]
        lines.append(f"| `{r['name']}` | {r['mean_success']:.3f} [{ci[0]:.2f}, {ci[1]:.2f}] | {r['latent_l1']:.4f} | "
                     f"{r['latent_cos']:.4f} | {r['action_mse']:.3f} | {_fmt(r.get('avg_er'), 2)} |")  # fmt: skip
    c = report["copy_first_frame"]
    lines.append(f"| copy the first frame (no model) | | {c['latent_l1']:.4f} | {c['latent_cos']:.4f} | | |")
    lines += ["", f"{rows[0]['episodes']} seeded episodes; mean success = the mean over tasks of the per-task success "
              "rate (VPP's MetaWorld table)."]  # fmt: skip
    return lines


def _long_chains(report: dict[str, Any]) -> list[str]:
    """The L-CALVIN table (the rows on longer chains), when the demo ran it."""
    lc = report.get("long_chains")
    if not lc:
        return []
    n = lc["chain_len"]
    lines = ["", f"## Chains of {n} (L-CALVIN)", "", "| variant | " + " | ".join(str(k) for k in range(1, n + 1)) +
             " | Avg Len (95 % CI) |", "|---|" + "---|" * n + "---|"]  # fmt: skip
    for r in lc["rows"]:
        ci = r["avg_len_ci95"]
        sr = " | ".join(f"{x:.2f}" for x in r["success_in_a_row"])
        lines.append(f"| `{r['name']}` | {sr} | {r['avg_len']:.3f} [{ci[0]:.2f}, {ci[1]:.2f}] |")
    lines.append("")
    pairs = [(name, "base", ch) for name, ch in lc["avg_len_change"].items()]
    if "change_over_control" in lc:
        pairs.append(("post_vpm_post_agm", CONTROL, lc["change_over_control"]))
    for name, ref, ch in pairs:
        lines.append(f"- `{name}` − `{ref}` Avg Len on {lc['rows'][0]['num_chains']} chains of {n}: "
                     f"{ch['mean_diff']:+.3f}, 95 % paired interval "
                     f"[{ch['ci95_low']:+.3f}, {ch['ci95_high']:+.3f}].")  # fmt: skip
    return lines


def write_report_md(report: dict[str, Any], out: Path) -> Path:
    """report.md: the tables of report.json with the plots and videos embedded."""
    rows, files = report["rows"], report["files"]
    chains = report["metric"] == "chains"
    lines = [f"# VAMPO demo — {report['benchmark']}", "", f"Base policy: {report['base']}.", ""]
    if report.get("protocol"):
        lines += [f"Protocol: {report['protocol']}.", ""]
    control = (f", and the retrain control `{CONTROL}` (the base AGM retrained the same way on the base VPM's "
               "features)") if any(r["name"] == CONTROL for r in rows) else ""  # fmt: skip
    lines += [
             "Three variants of the same video action model (the paper's Table 1 rows)" + control + ", evaluated on "
             f"the same {'chains' if chains else 'episodes'} with the same policy noise, drawn per "
             f"{'chain' if chains else 'episode'}. Latent metrics: held-out windows, "
             "ODE predictions from the same x_T, future frames only.", ""]  # fmt: skip
    lines += _table(report)
    c, d = report["copy_first_frame"], report["latent_l1_change"]
    lines += [
        "",
        f"- Copy-the-first-frame baseline: latent L1 {c['latent_l1']:.4f}, cos {c['latent_cos']:.4f}.",
        f"- Post-trained − base latent L1: {d['mean_diff']:+.4f}, 95 % paired bootstrap interval "
        f"[{d['ci95_low']:+.4f}, {d['ci95_high']:+.4f}] over {report['heldout_windows']} windows.",
    ]
    what = "Avg Len" if chains else "success per episode"
    for name, ch in report["avg_len_change" if chains else "success_change"].items():
        lines.append(f"- `{name}` − `base` {what}: {ch['mean_diff']:+.3f}, 95 % paired interval "
                     f"[{ch['ci95_low']:+.3f}, {ch['ci95_high']:+.3f}].")  # fmt: skip
    if "change_over_control" in report:
        ch = report["change_over_control"]
        lines.append(f"- `post_vpm_post_agm` − `{CONTROL}` {what} (what post-training adds beyond the retrain "
                     f"itself): {ch['mean_diff']:+.3f}, 95 % paired interval "
                     f"[{ch['ci95_low']:+.3f}, {ch['ci95_high']:+.3f}].")  # fmt: skip
    lines += _long_chains(report)
    lines += _diagnosis(report)
    lines += _pictures(files, "Closed loop (static camera, first chain)" if chains else
                       "Closed loop (static camera, first episode)")  # fmt: skip
    lines += ["## Per-task success", "", "| task | " + " | ".join(f"`{r['name']}`" for r in rows) + " |",
              "|---|" + "---|" * len(rows)]  # fmt: skip
    for t in sorted({t for r in rows for t in r["per_task_success"]}):
        lines.append(f"| {t} | " + " | ".join(_fmt(r["per_task_success"].get(t), 2) for r in rows) + " |")
    walls = report.get("stage_wall_s", {})
    note = " (this invocation; finished stages of an earlier run were skipped)" if report.get("resumed") else ""
    lines += ["", f"## Stage wall times (s){note}", "", " · ".join(f"{k} {v}" for k, v in walls.items()), ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def _pictures(files: dict[str, str], rollout_title: str) -> list[str]:
    """report.md's picture section: captioned plots, held-out clip GIFs, one closed-loop GIF per row."""
    lines = ["", "## Pictures", ""]
    for key, cap in CAPTIONS.items():
        if key in files:
            lines += [f"**{cap}**", "", f"![{cap}]({files[key]})", ""]
    vids = [v for k, v in files.items() if k.startswith("heldout_video")]
    if vids:
        lines += ["**Held-out clips, decoded: expert | base | post-trained**", ""]
        lines += [f"![held-out clip {i}]({v})" for i, v in enumerate(vids)] + [""]
    rollouts = [(k.removeprefix("rollout_video_"), v) for k, v in files.items() if k.startswith("rollout_video_")]
    if rollouts:
        lines += [f"**{rollout_title}**", ""]
        lines += [f"`{name}`: ![{name}]({v})" for name, v in rollouts] + [""]
    return lines
