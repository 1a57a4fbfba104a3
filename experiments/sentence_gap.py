"""Would more training paraphrases bring the evaluation sentences within reach of a head trained on them?

For each task of a suite: the unit-norm MiniLM distance from the sentence the evaluation tells
(`eval_instruction(task)`) to its nearest training paraphrase, and to the nearest training paraphrase of any other
task of the suite. `--extra FILE` (JSON: task or block-task pattern such as `turn_on_led` or
`rotate_{c}_block_right` → a list of sentences) adds candidate training sentences first, dropping any that is an
evaluation sentence word for word. Prints a table, then one JSON line.

    python experiments/sentence_gap.py --suite fixtures --extra experiments/blind_paraphrases.json
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def main() -> None:
    from vampo.data.text import SentenceEncoder
    from vampo.envs.tabletop.instructions import EVAL_INSTRUCTIONS, TRAIN_INSTRUCTIONS, eval_instruction
    from vampo.envs.tabletop.scene import BLOCK_NAMES
    from vampo.envs.tabletop.tasks import SUITES

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="fixtures", choices=sorted(SUITES))
    ap.add_argument("--extra", default=None, help="JSON file of candidate training sentences per task or pattern")
    args = ap.parse_args()

    train = {t: list(v) for t, v in TRAIN_INSTRUCTIONS.items()}
    dropped = 0
    if args.extra:
        with open(args.extra) as f:
            extra = json.load(f)
        for key, sentences in extra.items():
            tasks = [key.format(c=c) for c in BLOCK_NAMES] if "{c}" in key else [key]
            for task, c in zip(tasks, BLOCK_NAMES if "{c}" in key else [None], strict=True):
                if task not in train:
                    raise ValueError(f"--extra {args.extra}: unknown task or pattern {key!r}")
                for s in sentences:
                    s = s.format(c=c) if c else s
                    if s in EVAL_INSTRUCTIONS[task]:
                        dropped += 1
                    elif s not in train[task]:
                        train[task].append(s)
    enc, tasks = SentenceEncoder(), SUITES[args.suite]
    emb = {t: _unit(enc.encode(train[t])) for t in tasks}
    rows = []
    print(f"{'task':22s} {'train':>5s} {'own':>6s} {'other':>6s}  evaluation sentence")
    for t in tasks:
        e = _unit(enc.encode([eval_instruction(t)]))[0]
        own = float(np.linalg.norm(emb[t] - e, axis=1).min())
        other = min(float(np.linalg.norm(emb[u] - e, axis=1).min()) for u in tasks if u != t)
        rows.append({"task": t, "train": len(train[t]), "own": round(own, 3), "other": round(other, 3)})
        print(f"{t:22s} {len(train[t]):5d} {own:6.3f} {other:6.3f}  {eval_instruction(t)!r}")
    own = [r["own"] for r in rows]
    print(json.dumps({"suite": args.suite, "extra": args.extra, "dropped_as_eval": dropped,
                      "mean_own": round(float(np.mean(own)), 3), "max_own": max(own),
                      "closer_to_another_task": [r["task"] for r in rows if r["other"] < r["own"]], "rows": rows}))


if __name__ == "__main__":
    main()
