"""Where does a policy fail on the drawer, the lid and the switch: reaching the handle, holding it, or dragging it?

Runs a policy (a `VideoActionPolicy` folder, `shipped`, or `expert`) closed loop, one subtask per episode, from
`--per-task` start states per grasped-fixture task in each scene (`start_state_for_task`, CALVIN's 360 steps), and
counts per task how many episodes got the tcp into the handle's grasp zone in x, y and in x, y, z, held the handle
closed there (what the physics needs before the fixture follows), moved it, and finished the subtask
(`vampo.envs.tabletop.analysis.fixture_funnel`). For the closest approach to the handle it reports the median
offset tcp − zone centre in x, y and z (cm): a systematic offset says where the head aims.

    python experiments/fixture_reach.py --policy runs/fx_pm0/policy --per-task 2    # ≈ 3 min on 2 cores
    python experiments/fixture_reach.py --policy expert                             # every stage, ≈ 5 s

Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from vampo.envs.chains import run_chains
from vampo.envs.tabletop.analysis import FUNNEL, GRASPED, fixture_funnel, grasp_point
from vampo.envs.tabletop.chains import start_state_for_task
from vampo.envs.tabletop.env import TabletopVecEnv
from vampo.envs.tabletop.tasks import CATEGORY_OF, suite_tasks
from vampo.eval.controller import FEATURE_DTYPES


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True, help="a policy folder, shipped, or expert")
    ap.add_argument("--per-task", type=int, default=2, help="start states per task and scene")
    ap.add_argument("--scenes", default="A,B,C,D")
    ap.add_argument("--seed", type=int, default=7, help="draws the start states")
    ap.add_argument("--feature-dtype", default="fp32", choices=list(FEATURE_DTYPES),
                    help="bf16 is 8× slower on CPUs without bf16 units (docs/design.md §12)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    t0 = time.time()
    tasks = [t for t in suite_tasks("fixtures") if CATEGORY_OF[t] in GRASPED]
    rng = np.random.default_rng(args.seed)
    seqs = [(sc, start_state_for_task(t, sc, rng), (t,)) for t in tasks for sc in args.scenes.split(",")
            for _ in range(args.per_task)]  # fmt: skip
    env = TabletopVecEnv.for_sequences(seqs)
    if args.policy == "expert":
        from vampo.envs.tabletop.experts import ExpertController

        ctrl = ExpertController([s for s, _, _ in seqs])
    else:
        from vampo.envs.tabletop.environment import eval_instruction
        from vampo.pipeline.evaluate import load_policy, policy_factory

        ctrl = policy_factory(load_policy(args.policy), None, 0, feature_dtype=args.feature_dtype)(
            len(seqs), eval_instruction
        )
    rows: list[tuple[np.ndarray, np.ndarray]] = []

    def observer(obs, state, action):
        if action is not None:
            rows.append((state["robot_obs"].copy(), state["scene_obs"].copy()))

    res = run_chains(ctrl, seqs, env, max_steps=360, progress=False, observer=observer)
    robot, scene = np.stack([r for r, _ in rows]), np.stack([s for _, s in rows])  # (T, N, ·)
    names = [c[0] for _, _, c in seqs]
    funnel = fixture_funnel(names, robot, scene, env.layout)
    per_task = {}
    for t in tasks:
        j = np.array([i for i, n in enumerate(names) if n == t])
        lay = env.layout.subset(j)
        hxy = np.stack([grasp_point(CATEGORY_OF[t], scene[k, j], lay) for k in range(len(scene))])  # (T, n, 2)
        hx, hy, z0, z1 = GRASPED[CATEGORY_OF[t]][1]
        d = robot[:, j, :2] - hxy
        dz = robot[:, j, 2] - (z0 + z1) / 2
        # the closest step of each episode to the zone's centre, in units of the zone's half-extents
        k = np.argmin(np.hypot(np.hypot(d[..., 0] / hx, d[..., 1] / hy), dz / ((z1 - z0) / 2)), 0)
        at = d[k, np.arange(len(j))]
        per_task[t] = {
            "episodes": len(j),
            **{s: int(funnel[s][j].sum()) for s in FUNNEL},
            "done": int(sum(res.chains[i].completed for i in j)),
            "closest_dx_cm": round(100 * float(np.median(at[:, 0])), 1),
            "closest_dy_cm": round(100 * float(np.median(at[:, 1])), 1),
            "closest_dz_cm": round(100 * float(np.median(dz[k, np.arange(len(j))])), 1),
        }
    print(json.dumps({"experiment": "fixture_reach", "policy": args.policy, "scenes": args.scenes,
                      "per_task_scene": args.per_task, "tasks": per_task,
                      "wall_s": round(time.time() - t0, 1)}))  # fmt: skip


if __name__ == "__main__":
    main()
