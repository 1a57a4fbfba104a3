"""Pictures for the docs: a grid of the four scene variants (static + gripper camera) and a GIF of an
expert executing an instruction chain."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vampo.envs.tabletop import scene as S
from vampo.envs.tabletop.chains import eval_sequences
from vampo.envs.tabletop.env import TabletopVecEnv
from vampo.envs.tabletop.instructions import eval_instruction
from vampo.envs.tabletop.rollout import run_expert_chains
from vampo.envs.tabletop.scene import SCENES, sample_start_state


def showcase_state(scene: str, seed: int = 0) -> dict[str, np.ndarray]:
    """A state that shows every fixture: drawer open with a block in it, lid right, LED and bulb on."""
    st = sample_start_state(scene, np.random.default_rng(seed))
    sc = st["scene_obs"]
    sc[[S.SLIDER, S.DRAWER, S.SWITCH, S.LIGHTBULB, S.LED]] = (S.SLIDER_MAX, S.DRAWER_MAX, S.SWITCH_MAX, 1.0, 1.0)
    lay = S.layout_of(scene)
    b6 = sc[S.BLOCK0 :].reshape(3, 6)
    b6[0, :3] = (-0.12, -0.05, S.BLOCK_HALF)
    b6[1, :3] = (*lay.slider_slots(sc[None, S.SLIDER])[0][0], S.BLOCK_HALF)
    b6[2, :3] = (*lay.drawer_slots(sc[None, S.DRAWER])[0][0], S.DRAWER_FLOOR + S.BLOCK_HALF)
    st["robot_obs"][:3] = (0.05, -0.08, 0.12)
    return st


def save_scene_grid(path: str | Path, image_size: int = 128, gripper_size: int = 64) -> Path:
    """PNG: one row per scene variant: a random start state, the showcase state, and their gripper views."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted(SCENES)
    env = TabletopVecEnv(2 * len(names), [n for n in names for _ in range(2)], image_size, gripper_size)
    states = [s for n in names for s in (sample_start_state(n, np.random.default_rng(3)), showcase_state(n))]
    obs = env.reset(states={k: np.stack([s[k] for s in states]) for k in ("robot_obs", "scene_obs")})
    fig, axes = plt.subplots(len(names), 4, figsize=(8, 2.1 * len(names)), dpi=80)
    titles = ["start state", "drawer open, lid right, LED + bulb on", "gripper camera", "gripper camera"]
    for r, name in enumerate(names):
        i = 2 * r
        imgs = [obs["rgb_static"][i], obs["rgb_static"][i + 1], obs["rgb_gripper"][i], obs["rgb_gripper"][i + 1]]
        for c, img in enumerate(imgs):
            ax = axes[r, c]
            ax.imshow(img, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(titles[c], fontsize=7)
        axes[r, 0].set_ylabel(f"scene {name}", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def save_chain_gif(path: str | Path, scene: str = "D", length: int = 5, seed: int = 2, image_size: int = 128,
                   gripper_size: int = 64, every: int = 3) -> tuple[Path, tuple[str, ...]]:  # fmt: skip
    """GIF of the scripted expert executing one chain: static view, gripper view, current instruction."""
    import imageio.v2 as imageio
    from PIL import Image, ImageDraw

    sc, state, chain = eval_sequences(1, length, scene, seed=seed)[0]
    res = run_expert_chains([sc], [state], [chain], np.random.default_rng(seed), record=True, image_size=image_size,
                            gripper_size=gripper_size, depth=False)[0]  # fmt: skip
    frames = []
    bounds = res.success_frames
    for t in range(0, len(res.rel_actions), every):
        k = int(np.searchsorted(bounds, t, side="right"))
        k = min(k, len(chain) - 1)
        static = res.frames["rgb_static"][t]
        grip = np.zeros((image_size, gripper_size, 3), np.uint8)
        grip[:gripper_size] = res.frames["rgb_gripper"][t]
        canvas = Image.fromarray(np.concatenate([static, grip], 1))
        strip = Image.new("RGB", (canvas.width, 28), (20, 20, 24))
        draw = ImageDraw.Draw(strip)
        draw.text((4, 2), f"{k + 1}/{len(chain)} {chain[k]}", fill=(255, 255, 255))
        draw.text((4, 14), f'"{eval_instruction(chain[k])}"', fill=(200, 200, 120))
        full = Image.new("RGB", (canvas.width, canvas.height + strip.height))
        full.paste(canvas, (0, 0))
        full.paste(strip, (0, canvas.height))
        frames.append(np.asarray(full))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, frames, duration=0.1, loop=0)
    return path, chain
