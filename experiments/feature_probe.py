"""Do a policy's first-step VPM features carry what its actions need? Probes on frozen features.

The image AGM on the demo suite finishes 19 % of first subtasks where an MLP told the scene variant, the arm state
and the task finishes 80 % (docs/results.md, "The demo suite"). This asks where the gap is: in the features (they
do not say which layout the arm is in) or in the heads trained on them. It extracts the first-step features of a
policy folder's VPM (the Video Former's input, one seeded x_T per window, as `train-agm` caches them) for training
windows and held-out windows of two latent caches, then fits on the frozen features:

- a linear scene probe (which of the scene variants the window comes from), scored on the held-out windows;
- MLP regressions of the 10-action chunk from (features | scene one-hot | nothing) + task one-hot, with and without
  proprioception, scored by held-out MSE — the same target and inputs the AGM and the imitation ceiling have.

    python experiments/feature_probe.py --policy runs/fx_agm/policy --latents runs/fx_cache \
        --heldout-latents runs/fx_cache_val --data runs/fx/training --heldout-data runs/fx/validation --stride 4

Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from vampo.data.latents import open_latents
from vampo.envs.tabletop.tasks import TASKS
from vampo.models.policy import VideoActionPolicy
from vampo.pipeline.train_agm import extract_features


def episode_scenes(data: Path) -> list[str]:
    """Scene variant of each recorded episode (generation_state.json of a `vampo data generate` split)."""
    return json.loads((data / "generation_state.json").read_text())["scenes"]


def window_table(ds, idx: list[int], scenes: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(scene index, task index) per window."""
    names = sorted(set(scenes))
    sc, tk = [], []
    for i in idx:
        it = ds[i]
        sc.append(names.index(scenes[int(it["episode"])]))
        tk.append(TASKS.index(it["task"]))
    return np.array(sc), np.array(tk)


def fit_mlp(x: torch.Tensor, y: torch.Tensor, xv: torch.Tensor, yv: torch.Tensor, steps: int, seed: int,
            classify: bool = False, hidden: int = 256) -> float:  # fmt: skip
    """Held-out MSE (regression) or accuracy (classify) of a 2-layer MLP (a linear probe when hidden=0)."""
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    mu, sd = x.mean(0), x.std(0).clamp_min(1e-3)
    x, xv = (x - mu) / sd, (xv - mu) / sd
    out = int(y.max()) + 1 if classify else y.shape[1]
    net = (nn.Linear(x.shape[1], out) if hidden == 0 else
           nn.Sequential(nn.Linear(x.shape[1], hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                         nn.Linear(hidden, out)))  # fmt: skip
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-2)
    loss_fn = nn.CrossEntropyLoss() if classify else nn.MSELoss()
    for _ in range(steps):
        j = torch.randint(0, x.shape[0], (256,), generator=g)
        loss = loss_fn(net(x[j]), y[j])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        p = net(xv)
        return float((p.argmax(1) == yv).float().mean()) if classify else float(((p - yv) ** 2).mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policy", required=True, help="policy folder (its vpm/ gives the features)")
    ap.add_argument("--latents", required=True, help="training latent cache (`vampo encode`)")
    ap.add_argument("--heldout-latents", required=True, help="held-out latent cache")
    ap.add_argument("--data", required=True, help="the training cache's recorded split (for each episode's scene)")
    ap.add_argument("--heldout-data", required=True, help="the held-out cache's recorded split")
    ap.add_argument("--stride", type=int, default=4, help="every k-th training window")
    ap.add_argument("--steps", type=int, default=3000, help="probe training steps (batch 256)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", default=None, help="a .pt file to keep the extracted features in (reused when present)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    t0 = time.time()
    policy = VideoActionPolicy.from_pretrained(args.policy).eval()
    ds, dv = open_latents(args.latents, "probe"), open_latents(args.heldout_latents, "probe")
    idx, idv = list(range(0, len(ds), args.stride)), list(range(len(dv)))
    if args.cache and Path(args.cache).is_file():
        ft, fv = torch.load(args.cache, weights_only=False)
    else:
        ft, fv = (extract_features(policy, d, i, 64, args.seed, progress=True) for d, i in ((ds, idx), (dv, idv)))
        if args.cache:
            torch.save((ft, fv), args.cache)
    st, tt = window_table(ds, idx, episode_scenes(Path(args.data)))
    sv, tv = window_table(dv, idv, episode_scenes(Path(args.heldout_data)))
    t_feat = time.time() - t0

    cams = len(policy.cfg.cameras)

    def summary(fc, side: int) -> torch.Tensor:
        """Mean over the clip's frames (each carries the conditioning image), pooled to side² tokens per camera."""
        t = fc.tokens.float().mean(1)  # (N, cams·h·w, C)
        n, _, c = t.shape
        h = int(round((t.shape[1] // cams) ** 0.5))
        t = t.reshape(n, cams, h, h, c).permute(0, 1, 4, 2, 3).reshape(n, cams * c, h, h)
        return torch.nn.functional.adaptive_avg_pool2d(t, side).flatten(1)  # (N, cams·C·side²)

    def onehot(v: np.ndarray, n: int) -> torch.Tensor:
        return torch.nn.functional.one_hot(torch.as_tensor(v), n).float()

    n_sc, n_tk = int(max(st.max(), sv.max())) + 1, len(TASKS)
    parts = {
        "features": (summary(ft, 4), summary(fv, 4)),
        "features_2x2": (summary(ft, 2), summary(fv, 2)),
        "features_1x1": (summary(ft, 1), summary(fv, 1)),
        "scene": (onehot(st, n_sc), onehot(sv, n_sc)),
        "none": (torch.zeros(len(idx), 0), torch.zeros(len(idv), 0)),
    }
    task = (onehot(tt, n_tk), onehot(tv, n_tk))
    prop = (ft.proprio, fv.proprio)
    y, yv = ft.actions.flatten(1), fv.actions.flatten(1)
    res: dict[str, float] = {}
    for name in ("features", "features_1x1"):
        acc = fit_mlp(parts[name][0], torch.as_tensor(st), parts[name][1], torch.as_tensor(sv), 1000, args.seed,
                      classify=True, hidden=0)  # fmt: skip
        res[f"scene_probe_linear_acc_{name}"] = round(acc, 4)
    for name, (a, av) in parts.items():
        for with_p in (True, False):
            if with_p and prop[0] is None:
                continue
            x = torch.cat([a, task[0]] + ([prop[0]] if with_p else []), 1)
            xv = torch.cat([av, task[1]] + ([prop[1]] if with_p else []), 1)
            key = f"mse_{name}{'+proprio' if with_p else ''}+task"
            res[key] = round(fit_mlp(x, y, xv, yv, args.steps, args.seed), 5)
    res["mse_mean_guess"] = round(float(((yv - y.mean(0)) ** 2).mean()), 5)
    print(json.dumps({"experiment": "feature_probe", "policy": args.policy, "train_windows": len(idx),
                      "heldout_windows": len(idv), **res, "feature_s": round(t_feat, 1),
                      "wall_s": round(time.time() - t0, 1)}))  # fmt: skip


if __name__ == "__main__":
    main()
