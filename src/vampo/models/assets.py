"""The base checkpoints shipped in the package (`vampo/assets/`): the tiny VPM + AGM for the built-in benchmark.

`vampo demo` post-trains a *released* pretrained VPM, as the paper does; these are that release at CPU scale.
They were produced by the commands below, recorded with their configs, metrics and wall times in
`vampo/assets/tiny_policy_build/README.md`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from vampo.models.presets import TINY_POOLED_POLICY, TINY_VPM, PolicyConfig

ASSETS = Path(__file__).resolve().parent.parent / "assets"
TINY_POLICY_DIR = ASSETS / "tiny_policy"  # VideoActionPolicy folder: vpm/ (unet/, vae/), video_former/, agm/
# The demo suite's head (env.suite=fixtures, scenes A–D): video_former/, agm/ and a vampo_policy.json whose "vpm"
# names ../tiny_policy/vpm — it was trained on that VPM's features, so the package holds one copy of the VPM.
SUITE_POLICY_DIR = ASSETS / "suite_policy"
# tiny_pooled trained with ln σ ~ N(0, 2²) (`vampo train-agm --preset suite`)
SUITE_POLICY = dataclasses.replace(
    TINY_POOLED_POLICY, agm=dataclasses.replace(TINY_POOLED_POLICY.agm, p_mean=0.0, p_std=2.0)
)

BUILD_COMMANDS = """\
vampo data generate --out runs/data --episodes 48 --seed 0
vampo data generate --out runs/data --split validation --episodes 8 --seed 1
vampo train-vae --preset full --out runs/vae data=runs/data/training
vampo encode --preset full --out runs/cache data=runs/data/training vae=runs/vae/vae
vampo encode --preset full --out runs/cache_val data=runs/data/validation vae=runs/vae/vae
vampo pretrain-vpm --preset full --out runs/vpm latents=runs/cache heldout_latents=runs/cache_val vae=runs/vae/vae \\
    loop.threads=2
# then 300 steps at lr 1e-4 (the shipped VPM resumed its run with the lr changed, which --resume now refuses;
# fine-tuning its output is the nearest command):
vampo pretrain-vpm --preset full --out runs/vpm_anneal init=runs/vpm/vpm latents=runs/cache \\
    heldout_latents=runs/cache_val loop.steps=300 loop.lr=1.0e-4 loop.warmup_steps=0 loop.threads=2
vampo data generate --out runs/data1000 --episodes 1000 --seed 3
vampo encode --preset full --out runs/cache_pad data=runs/data1000/training vae=runs/vpm_anneal/vpm every=24 \\
    pad_end=true
vampo train-agm --preset pooled --out runs/agm vpm=runs/vpm_anneal/vpm latents=runs/cache_pad \\
    heldout_latents=runs/cache_val
cp -r runs/agm/policy src/vampo/assets/tiny_policy"""


SUITE_BUILD = "src/vampo/assets/suite_policy_build/README.md"

# name → (folder, the policy preset its stored config must equal, how to build it)
SHIPPED: dict[str, tuple[Path, PolicyConfig, str]] = {
    "tiny": (TINY_POLICY_DIR, TINY_POOLED_POLICY, BUILD_COMMANDS),  # the full benchmark, trained on scenes A–C
    "suite": (SUITE_POLICY_DIR, SUITE_POLICY, f"the commands in {SUITE_BUILD}"),  # the demo suite, scenes A–D
}


def shipped_name(value: str) -> str | None:
    """`policy=` values that name a shipped policy: "shipped" (= "shipped:tiny") and "shipped:NAME"; None for
    anything else (a folder). An unknown NAME raises, listing the known ones."""
    if value == "shipped":
        return "tiny"
    if not value.startswith("shipped:"):
        return None
    name = value.split(":", 1)[1]
    if name not in SHIPPED:
        known = ", ".join(f"shipped:{n}" for n in SHIPPED)
        raise ValueError(f"{value!r}: no shipped policy {name!r} (shipped: {known})")
    return name


def shipped_policy_dir(name: str = "tiny") -> Path:
    """The folder of shipped policy `name`; FileNotFoundError with its build commands when absent."""
    if name not in SHIPPED:
        raise ValueError(f"no shipped policy {name!r} (shipped: {sorted(SHIPPED)})")
    path, _, build = SHIPPED[name]
    if not (path / "vampo_policy.json").is_file():
        raise FileNotFoundError(f"no shipped {name} policy at {path}; build it with:\n{build}")
    return path


def policy_dir(value: str, key: str) -> Path:
    """The policy folder a config value names: a shipped policy ("shipped", "shipped:NAME") or a folder; the
    error names config key `key`."""
    name = shipped_name(value)
    if name is not None:
        return shipped_policy_dir(name)
    path = Path(value)
    if not path.is_dir():
        raise FileNotFoundError(f"{key}: policy folder not found: {value} (or one of: "
                                f"{', '.join(['shipped', *(f'shipped:{n}' for n in SHIPPED)])})")  # fmt: skip
    return path


def load_shipped_policy(name: str = "tiny"):
    """Shipped policy `name` ("tiny": VPM `tiny` + policy `tiny_pooled`; "suite": the same VPM + the suite head),
    checked against its presets."""
    from vampo.models.policy import VideoActionPolicy, vpm_dir
    from vampo.models.vpm import VideoPredictionModel

    path = shipped_policy_dir(name)
    vpm_path = vpm_dir(path)
    vpm = VideoPredictionModel.from_pretrained(vpm_path, expected=_tiny_vpm_with_stored_vae(vpm_path))
    return VideoActionPolicy.from_pretrained(path, expected=SHIPPED[name][1], vpm=vpm)


def _tiny_vpm_with_stored_vae(vpm_path: Path):
    """TINY_VPM with the trained VAE's scaling factor (fitted at training time, so not a preset constant)."""
    from dataclasses import replace

    from vampo.models.checkpoint import read_json

    cfg_path = vpm_path / "vae" / "config.json"
    s = read_json(cfg_path).get("scaling_factor")
    if not isinstance(s, int | float) or isinstance(s, bool) or not s > 0:
        raise ValueError(f"{cfg_path}: key 'scaling_factor' must be a positive number, got {s!r}")
    s = float(s)
    return replace(
        TINY_VPM, vae=replace(TINY_VPM.vae, scaling_factor=s), cond=replace(TINY_VPM.cond, first_latent_scale=1 / s)
    )
