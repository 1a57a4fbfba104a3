"""Is a row's change larger than what another training seed of the same row gives?

Each `--row NAME=RESULTS[,RESULTS...]` names one row of a comparison and the `results.json` of its runs, one per
training seed (a single run for a row that has no seed, such as `base`), all evaluated on the same chains with the
same policy noise. Prints per row the Avg Len of each seed, their mean and standard deviation, and for every row
after the first its change in mean Avg Len against the first, with two 95 % bootstrap intervals: over chains only
(the seeds held fixed, as a demo's paired interval is), and over seeds and chains (chains resampled jointly, so the
pairing is kept, and each row's seeds resampled with replacement). Then one JSON line.

    python experiments/seed_spread.py --row post_agm=runs/ev_c0/results.json,runs/ev_c1/results.json \\
        --row post_vpm_post_agm=runs/ev_p0/results.json,runs/ev_p1/results.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def _completed(path: str) -> np.ndarray:
    """Subtasks completed per chain, in chain order; errors name the file."""
    r = json.loads(Path(path).read_text())
    if r.get("metric") != "chains" or "chains" not in r:
        raise ValueError(f"{path}: not a chain evaluation's results.json (no 'chains' list)")
    return np.array([float(c["completed"]) for c in r["chains"]])


def _interval(boots: np.ndarray) -> list[float]:
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return [round(float(lo), 3), round(float(hi), 3)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--row", action="append", required=True, help="NAME=RESULTS[,RESULTS...] (one file per seed)")
    ap.add_argument("--boot", type=int, default=4000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    rows: dict[str, np.ndarray] = {}
    for spec in args.row:
        name, _, files = spec.partition("=")
        if not name or not files:
            raise ValueError(f"--row {spec!r}: expected NAME=RESULTS[,RESULTS...]")
        rows[name] = np.stack([_completed(f) for f in files.split(",")])  # (seeds, chains)
    n = {a.shape[1] for a in rows.values()}
    if len(n) != 1:
        raise ValueError(f"the rows' runs have different chain counts {sorted(n)}: not the same chains")
    chains = n.pop()
    rng = np.random.default_rng(args.seed)
    ci = rng.integers(0, chains, size=(args.boot, chains))  # one chain resample for all rows: keeps the pairing
    si = {k: rng.integers(0, a.shape[0], size=(args.boot, a.shape[0])) for k, a in rows.items()}

    def chain_boot(a: np.ndarray) -> np.ndarray:  # (boot,): mean over the row's seeds of Avg Len, chains resampled
        return a.mean(0)[ci].mean(1)

    def seed_chain_boot(k: str) -> np.ndarray:  # seeds resampled per row, then chains
        a = rows[k]
        return np.stack([a[si[k][b]][:, ci[b]].mean() for b in range(args.boot)])

    first = next(iter(rows))
    out = {"chains": chains, "rows": {}, "change": {}}
    print(f"{'row':20s} {'seeds':>5s}  Avg Len per seed               mean    sd")
    for k, a in rows.items():
        per = a.mean(1)
        sd = float(per.std(ddof=1)) if len(per) > 1 else 0.0
        out["rows"][k] = {"avg_len": [round(float(x), 3) for x in per], "mean": round(float(per.mean()), 3),
                          "sd": round(sd, 3)}  # fmt: skip
        print(f"{k:20s} {len(per):5d}  {' '.join(f'{x:.3f}' for x in per):30s} {per.mean():.3f} {sd:.3f}")
    for k in list(rows)[1:]:
        diff = rows[k].mean(1).mean() - rows[first].mean(1).mean()
        over_chains = _interval(chain_boot(rows[k]) - chain_boot(rows[first]))
        over_both = _interval(seed_chain_boot(k) - seed_chain_boot(first))
        out["change"][f"{k} - {first}"] = {"mean_diff": round(float(diff), 3), "ci95_chains": over_chains,
                                           "ci95_seeds_and_chains": over_both}  # fmt: skip
        print(f"{k} − {first}: {diff:+.3f}; 95 % over chains {over_chains}, over seeds and chains {over_both}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
