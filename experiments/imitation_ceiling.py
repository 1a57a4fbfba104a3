"""How many subtasks can behaviour cloning finish at all, given this many demonstrations? A privileged ceiling.

An MLP reads the simulator's true state (`robot_obs` 15 + `scene_obs` 24 + a task one-hot) and the scene
variant's fixture coordinates (10: cabinet, drawer, button, LED, switch, bulb) — everything a vision policy has
to recover from pixels — and is trained with MSE to output the expert's next K relative actions (the AGM's
chunk). `scene_obs` says how far the drawer, lid and switch have moved, not where the variant put them (the
button lies at x = 0.10 in A, −0.10 in B, 0.25 in C): without the coordinates (`--no-layout`) the MLP cannot find
a fixture, and at 1000 episodes finishes no drawer, LED or bulb subtask in scene A instead of 6 of 6 LEDs.
It is then run closed loop, one subtask per episode, from `--per-task` start states per task in each scene
(`vampo.envs.tabletop.chains.start_state_for_task`, CALVIN's 360-step limit, gripper snapped to ±1 as
`binarize_gripper` does). No image policy trained on the same demonstrations can be expected to beat this
number; on the 48-episode split the shipped policy is trained on, it is 4 % in scene A and 1 % in D.
`--policy shipped,PATH` runs image policies (`VideoActionPolicy` folders) from the SAME start states.

    vampo data generate --out runs/data --episodes 48 --seed 0
    python benchmarks/imitation_ceiling.py --data runs/data/training          # ≈ 1 min on 2 cores
    python benchmarks/imitation_ceiling.py --data runs/data/training --policy shipped --per-task 2 --scenes A  # + 4 min
    python benchmarks/imitation_ceiling.py --data runs/data/training --quick  # ≈ 15 s

Prints one JSON line: windows, held-out MSE (windows of the last 10 % of annotations) vs the mean-chunk guess,
and the success rate per scene and task category (the MLP's, then each policy's under `policies`).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from torch import nn

from vampo.envs.tabletop.analysis import layout_features, state_windows, success_by_category

INPUTS = ("state", "proprio", "scene")


def input_columns(inputs: str, layout: bool) -> np.ndarray | None:
    """Columns of the (robot 15 | scene 24 | task 33 | layout 10) window each `--inputs` keeps (None: all)."""
    if inputs == "state":
        return None
    robot, task = np.arange(15), np.arange(39, 72)
    if inputs == "proprio":
        return np.concatenate([robot, task])
    if not layout:
        raise SystemExit("--inputs scene needs the fixture coordinates (drop --no-layout)")
    return np.concatenate([robot, task, np.arange(72, 82)])


class StateController:
    """Closed-loop controller of the MLP: the true state and the task in, the first `execute` actions out."""

    def __init__(self, net: nn.Module, mu: torch.Tensor, sd: torch.Tensor, chunk: int, execute: int,
                 scenes: list[str], layout: bool = True, cols: np.ndarray | None = None):  # fmt: skip
        from vampo.envs.tabletop.tasks import TASKS

        self.net, self.mu, self.sd, self.chunk, self.execute, self.cols = net, mu, sd, chunk, execute, cols
        self.onehot = np.zeros((len(scenes), len(TASKS)), np.float32)
        self.layout = (
            np.stack([layout_features(s) for s in scenes]) if layout else np.zeros((len(scenes), 0), np.float32)
        )

    def begin(self, state, tasks, mask):
        from vampo.envs.tabletop.tasks import task_id

        for i in np.flatnonzero(mask):
            self.onehot[i] = 0
            self.onehot[i, task_id(tasks[i])] = 1

    def act(self, obs, state, mask):
        x = np.concatenate([state["robot_obs"], state["scene_obs"], self.onehot, self.layout], 1)
        x = x if self.cols is None else x[:, self.cols]
        with torch.no_grad():
            y = self.net((torch.as_tensor(x, dtype=torch.float32) - self.mu) / self.sd).numpy()
        y = y.reshape(len(x), self.chunk, 7)  # (N, K, 7)
        y[..., 6] = np.where(y[..., 6] >= 0, 1.0, -1.0)  # binary gripper, as PolicyConfig.binarize_gripper
        return y[:, : self.execute]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a training split folder (CALVIN layout, from `vampo data generate`)")
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--hidden", type=int, default=512)
    ap.add_argument("--chunk", type=int, default=10, help="actions per prediction (the AGM's K)")
    ap.add_argument("--execute", type=int, default=10, help="actions of each chunk executed before re-planning")
    ap.add_argument("--per-task", type=int, default=3, help="closed-loop start states per task and scene")
    ap.add_argument("--scenes", default="A,D", help="comma-separated scenes to evaluate in (training: A, B, C)")
    ap.add_argument("--policy", default="", help="comma-separated image policies to run too: shipped or folders")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument(
        "--no-layout",
        action="store_true",
        help="hide the fixture coordinates (the MLP then cannot tell scene variants apart: the pre-2026-12-15 numbers)",
    )
    ap.add_argument("--suite", default="all", help="the tasks evaluated: all or fixtures (vampo.envs.tabletop.SUITES)")
    ap.add_argument(
        "--inputs",
        default="state",
        choices=INPUTS,
        help="state: everything; proprio: robot_obs + task only (what the arm's state and the instruction tell, "
        "i.e. blind); scene: proprio + the scene variant's fixture coordinates (blind to fixture states)",
    )
    ap.add_argument("--chains", type=int, default=0, help="also run this many 5-task chains of the suite (Avg Len)")
    ap.add_argument("--quick", action="store_true", help="500 steps, 1 start per task, scene A (numbers mean little)")
    args = ap.parse_args()
    if args.quick:
        args.steps, args.per_task, args.scenes = 500, 1, "A"
    if not 1 <= args.execute <= args.chunk:
        raise SystemExit(f"--execute must be in [1, --chunk={args.chunk}], got {args.execute}")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    from vampo.envs.chains import run_chains
    from vampo.envs.tabletop.chains import eval_sequences, start_state_for_task
    from vampo.envs.tabletop.env import TabletopVecEnv
    from vampo.envs.tabletop.tasks import suite_tasks

    tasks = suite_tasks(args.suite)
    t0 = time.time()
    X, Y, A, n_ann = state_windows(args.data, args.chunk, layout=not args.no_layout)
    cols = input_columns(args.inputs, not args.no_layout)
    X = X if cols is None else X[:, cols]
    held = A >= int(0.9 * n_ann)  # the last 10 % of annotations: held-out subtasks, not held-out frames
    X, Y = torch.as_tensor(X), torch.as_tensor(Y)
    mu, sd = X[~held].mean(0), X[~held].std(0).clamp_min(1e-3)  # constant inputs (unused one-hots) stay finite
    net = nn.Sequential(
        nn.Linear(X.shape[1], args.hidden), nn.GELU(), nn.Linear(args.hidden, args.hidden), nn.GELU(),
        nn.Linear(args.hidden, args.chunk * 7),
    )  # fmt: skip
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps)
    train = torch.as_tensor(np.flatnonzero(~held))
    g = torch.Generator().manual_seed(args.seed)
    for _ in range(args.steps):
        b = train[torch.randint(len(train), (args.batch_size,), generator=g)]
        loss = ((net((X[b] - mu) / sd) - Y[b]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    net.eval()
    with torch.no_grad():
        val_mse = ((net((X[held] - mu) / sd) - Y[held]) ** 2).mean().item()
    guess_mse = ((Y[~held].mean(0) - Y[held]) ** 2).mean().item()
    train_s = time.time() - t0

    def run(make_ctrl, seqs) -> tuple[float, dict[str, float]]:
        # both controllers act without grad
        res = run_chains(
            make_ctrl([s for s, _, _ in seqs]), seqs, TabletopVecEnv.for_sequences(seqs), max_steps=360, progress=False
        )
        return success_by_category(seqs, [r.completed for r in res.chains])

    controllers = {
        "state_mlp": lambda sc: StateController(net, mu, sd, args.chunk, args.execute, sc, not args.no_layout, cols)
    }
    if args.policy:
        from vampo.data.text import SentenceEncoder
        from vampo.envs.tabletop.environment import eval_instruction
        from vampo.eval.controller import PolicyController
        from vampo.pipeline.evaluate import load_policy

        encoder = SentenceEncoder()
        for name in args.policy.split(","):
            pol = load_policy(name)
            controllers[name] = lambda sc, pol=pol: PolicyController(
                pol, len(sc), encoder, pol.cfg.cameras, eval_instruction, seed=args.seed
            )
    rng = np.random.default_rng(args.seed)
    results: dict[str, dict[str, dict]] = {name: {"subtask_success": {}, "per_category": {}} for name in controllers}
    for scene in args.scenes.split(","):
        seqs = [(scene, start_state_for_task(t, scene, rng), (t,)) for t in tasks for _ in range(args.per_task)]
        for name, make in controllers.items():
            rate, cats = run(make, seqs)
            results[name]["subtask_success"][scene] = rate
            results[name]["per_category"][scene] = cats
    if args.chains:  # the suite's 5-task chains over all evaluated scenes, as `vampo evaluate` draws them
        seqs = eval_sequences(args.chains, 5, args.scenes.split(","), seed=args.seed, suite=args.suite)
        for name, make in controllers.items():
            res = run_chains(make([s for s, _, _ in seqs]), seqs, TabletopVecEnv.for_sequences(seqs), max_steps=360,
                             progress=False)  # fmt: skip
            done = np.array([r.completed for r in res.chains])
            results[name]["chains"] = {"n": len(seqs), "avg_len": round(float(done.mean()), 3),
                                       "in_a_row": [round(float((done > k).mean()), 3) for k in range(5)]}  # fmt: skip
    mlp = results.pop("state_mlp")
    print(json.dumps({
        "benchmark": "imitation_ceiling", "data": args.data, "annotations": n_ann, "windows": int(len(X)),
        "heldout_windows": int(held.sum()), "layout": not args.no_layout, "inputs": args.inputs, "suite": args.suite,
        "steps": args.steps, "execute": args.execute,
        "heldout_mse": round(val_mse, 4), "mean_guess_mse": round(guess_mse, 4),
        "episodes_per_scene_task": args.per_task, **mlp, "policies": results,
        "train_s": round(train_s, 1), "wall_s": round(time.time() - t0, 1),
    }))  # fmt: skip


if __name__ == "__main__":
    main()
