"""`vampo ablate`: the paper's ablations (Tables S3–S6) at our scale, as one table.

Each variant is the demo's post-training with a few config keys changed (post-training steps, GRPO vs DDPO,
1-step vs 5-step SDE, latent vs pixel reward). Every row gets the same evaluation: held-out latent L1/cos from
the same x_T as the base VPM (with a paired interval of the change), and closed-loop chains of the post-trained
VPM with the base AGM (the paper's `post_vpm` setting; retraining the AGM per row would multiply the cost).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vampo.pipeline.demo import DemoConfig

log = logging.getLogger(__name__)

STAGE = "ablate"


def _default_variants() -> dict[str, list[str]]:
    return {
        "grpo_1step_latent": [],  # the paper's setting
        "fewer_steps": ["fit.steps=10"],
        "ddpo": ["grpo.algo=ddpo"],
        "sde_5step": ["grpo.stochastic_steps=5"],
        "pixel_reward": ["grpo.reward=pixel"],
    }


@dataclass
class AblateConfig:
    """`vampo ablate`: the demo's data/base/evaluation settings and the post-training variants to compare."""

    PRESET_STAGE = STAGE  # `preset: NAME` in a mapping of this config loads configs/{STAGE}_{NAME}.yaml

    # The demo preset whose data, base policy, post-training defaults and evaluation every row shares
    # (its resolved config is written to OUT/demo_config.yaml), and overrides of it.
    demo: str = "full"
    demo_overrides: list[str] = field(default_factory=list)
    # Row name → `key=value` overrides of `demo.post_train` (e.g. grpo.algo=ddpo); [] is the paper's setting.
    variants: dict[str, list[str]] = field(default_factory=_default_variants)
    # Also evaluate the base policy as the first row (the reference every change is measured against).
    include_base: bool = True


def ablate(cfg: AblateConfig, out: str | Path) -> dict[str, Any]:
    """Run (or resume) every variant into `out`; writes ablation.json and ablation.md, returns the former."""
    from vampo.config import apply_overrides, load_config, save_config
    from vampo.data.latents import LatentDataset
    from vampo.data.text import SentenceEncoder
    from vampo.eval.protocol import paired_bootstrap_diff
    from vampo.eval.video import latent_metrics
    from vampo.models.policy import VideoActionPolicy, vpm_dir
    from vampo.models.vpm import VideoPredictionModel
    from vampo.pipeline.demo import (
        base_stage,
        check_config,
        data_stage,
        encode_stage,
        encoding_vpm,
        evaluate_stage,
        post_train_stage,
    )
    from vampo.pipeline.pretrain_vpm import heldout_predictions
    from vampo.pipeline.report import _units
    from vampo.train import BOOKKEEPING, RunFolder, torch_threads

    out = Path(out)
    d = load_config(DemoConfig, cfg.demo, cfg.demo_overrides, stage="demo")
    check_config(d)
    if not cfg.variants:
        raise ValueError("ablate config key 'variants' is empty: give at least one name → overrides entry")
    # Checked before any work starts.
    post_cfgs = {name: apply_overrides(d.post_train, ov, f"ablate config key 'variants.{name}'")
                 for name, ov in cfg.variants.items()}  # fmt: skip
    with RunFolder(out, STAGE, cfg, resume=True, exempt=BOOKKEEPING) as run, torch_threads(d.threads):
        save_config(d, out / "demo_config.yaml")
        t0 = time.time()
        encoder = SentenceEncoder()
        data = data_stage(d, out, encoder)
        cache = encode_stage(d, data, encoding_vpm(d), out)
        base_dir = base_stage(d, cache, out)
        vpm_dirs = {}
        for i, (name, pt) in enumerate(post_cfgs.items()):
            t = time.time()
            vpm_dirs[name] = post_train_stage(pt, vpm_dir(base_dir), cache, out / "variants" / name / "post_train")
            run.log(i + 1, stage=f"post_train_{name}", wall_s=round(time.time() - t, 1))

        base = VideoActionPolicy.from_pretrained(base_dir).eval()
        vpms = {"base": base.vpm, **{n: VideoPredictionModel.from_pretrained(p).eval() for n, p in vpm_dirs.items()}}
        val = LatentDataset(cache[1])
        preds, x0 = heldout_predictions(vpms, val, list(range(min(d.heldout, len(val)))), d.latent_steps, d.seed)
        lat = latent_metrics(preds, x0)

        names = (["base"] if cfg.include_base else []) + list(cfg.variants)
        results = {}
        for name in names:
            policy = base if name == "base" else VideoActionPolicy.from_pretrained(base_dir, vpm=vpms[name]).eval()
            results[name] = evaluate_stage(d, name, policy, encoder, out)
        ref = results.get("base")
        chains = next(iter(results.values()))["metric"] == "chains"
        rows = []
        for name in names:
            r = results[name]
            row: dict[str, Any] = {
                "name": name,
                "overrides": cfg.variants.get(name, []),
                "latent_l1": lat[name]["l1"],
                "latent_cos": lat[name]["cos"],
            }
            if chains:
                row.update(success_in_a_row=r["success_in_a_row"], avg_len=r["avg_len"],
                           avg_len_ci95=r["avg_len_ci95"])  # fmt: skip
            else:
                row["mean_success"] = r["mean_success"]
            if name != "base":
                row["latent_l1_change"] = paired_bootstrap_diff(lat["base"]["l1_per_sample"],
                                                                lat[name]["l1_per_sample"])  # fmt: skip
                summary = json.loads((out / "variants" / name / "post_train" / "summary.json").read_text())
                row["iterations"] = summary.get("iterations")
                if ref is not None:
                    row["avg_len_change" if chains else "success_change"] = paired_bootstrap_diff(_units(ref),
                                                                                                  _units(r))
            rows.append(row)
        table = {"rows": rows, "metric": "chains" if chains else "episodes",
                 "copy_first_frame_l1": lat["copy_first_frame"]["l1"], "heldout_windows": int(x0.shape[0]),
                 "num_chains": ref["num_chains"] if ref is not None and chains else None,
                 "wall_s": round(time.time() - t0, 1)}  # fmt: skip
        (out / "ablation.json").write_text(json.dumps(table, indent=1) + "\n")
        write_ablation_md(table, out / "ablation.md")
        run.log(len(post_cfgs) + 1, stage="report", total_wall_s=table["wall_s"])
        run.finish()
    return table


def write_ablation_md(table: dict[str, Any], path: Path) -> Path:
    """The ablation table: one row per variant, the base first."""
    head = "Avg Len" if table["metric"] == "chains" else "mean success"
    lines = [
        "# VAMPO ablations (post-trained VPM + base AGM)",
        "",
        f"Held-out latent metrics over {table['heldout_windows']} windows (same x_T for every row; copy-first-frame "
        f"L1 {table['copy_first_frame_l1']:.4f}); closed loop as the demo's evaluation.",
        "",
        f"| variant | overrides | iterations | latent L1 ↓ | Δ L1 (95 % CI) | latent cos ↑ | {head} "
        f"| Δ {head} (95 % CI) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in table["rows"]:
        dl = r.get("latent_l1_change")
        da = r.get("avg_len_change", r.get("success_change"))
        dls = f"{dl['mean_diff']:+.4f} [{dl['ci95_low']:+.4f}, {dl['ci95_high']:+.4f}]" if dl else "—"
        das = f"{da['mean_diff']:+.3f} [{da['ci95_low']:+.3f}, {da['ci95_high']:+.3f}]" if da else "—"
        ov = ", ".join(f"`{o}`" for o in r["overrides"]) or "—"
        lines.append(
            f"| `{r['name']}` | {ov} | {r.get('iterations', '—')} | {r['latent_l1']:.4f} | {dls} | "
            f"{r['latent_cos']:.4f} | {r.get('avg_len', r.get('mean_success')):.3f} | {das} |"
        )
    path.write_text("\n".join(lines) + "\n")
    return path
