"""Where does a chain evaluation's time go, by the step budget: in subtasks that succeed, or in failures waiting out
`max_steps`? And what would a shorter budget cost in successes?

Reads a `vampo evaluate` results.json of a chain environment (its `chains` list keeps the env steps of every
attempted subtask; a failure ran out of the budget) and prints one JSON line: the budget, env steps in all and the
share spent in failed attempts, the steps successes took (median, 90th and 99th percentile, max), and, for each
shorter budget in `--budgets`, the Avg Len the same chains would have scored (a success that took more steps than
the budget becomes the chain's last, failed attempt) and the share of the env steps it would have taken.

    python experiments/step_budget.py runs/eval/results.json --budgets 120 180 240
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def rescore(chains: list[dict], budget: int) -> tuple[float, int]:
    """(Avg Len, env steps) of `chains` had every attempt been cut at `budget` steps."""
    done, steps = 0, 0
    for c in chains:
        for j, s in enumerate(c["steps"]):
            if j < c["completed"] and s <= budget:
                done, steps = done + 1, steps + s
            else:  # this attempt fails under the budget and ends the chain
                steps += budget
                break
    return done / len(chains), steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path, help="results.json of `vampo evaluate` on chains")
    ap.add_argument("--budgets", type=int, nargs="+", default=[120, 180, 240])
    args = ap.parse_args()
    res = json.loads(args.results.read_text())
    chains = res.get("chains") or []
    if res.get("metric") != "chains" or not chains or "steps" not in chains[0]:
        raise SystemExit(f"{args.results}: no chains with per-subtask 'steps' (written by vampo evaluate since this "
                         "script was added)")  # fmt: skip
    ok = np.array([s for c in chains for s in c["steps"][: c["completed"]]])
    total = sum(sum(c["steps"]) for c in chains)
    failed = sum(sum(c["steps"][c["completed"] :]) for c in chains)
    fails = [c["steps"][c["completed"]] for c in chains if c["completed"] < len(c["steps"])]
    budget = max(fails) if fails else None  # a failed attempt ran out of max_steps
    out = {
        "results": str(args.results), "num_chains": len(chains), "avg_len": res["avg_len"], "env_steps": total,
        "failed_share": round(failed / total, 3), "successes": int(ok.size),
        "success_steps": {"median": float(np.median(ok)), "p90": float(np.percentile(ok, 90)),
                          "p99": float(np.percentile(ok, 99)), "max": int(ok.max())} if ok.size else None,
        "budget": budget,
        "shorter": {b: dict(zip(("avg_len", "steps_share"), (round(a, 3), round(s / total, 3)), strict=True))
                    for b in args.budgets for a, s in [rescore(chains, b)]},
    }  # fmt: skip
    print(json.dumps(out))


if __name__ == "__main__":
    main()
