"""`vampo selfcheck`: the samplers against the closed-form Gaussian denoiser, as a table."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("selfcheck", help="check the samplers against the closed-form Gaussian denoiser")
    p.add_argument("--samples", type=int, default=20000, help="samples per sampler (default 20000)")
    p.add_argument("--steps", type=int, default=18, help="Karras steps (default 18)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the rows as one JSON line instead of a table")
    p.set_defaults(handler=_selfcheck)


def selfcheck_rows(samples: int = 20000, steps: int = 18, seed: int = 0, m: float = 0.3, s: float = 0.5):
    """Empirical vs exact mean/std of the final sample for ODE, hybrid k=1,5 and fully ancestral."""
    import torch

    from vampo.diffusion import hybrid_sample, karras_sigmas
    from vampo.diffusion.gaussian import GaussianDenoiser, exact_moments

    sigmas = karras_sigmas(steps, 0.002, 80.0)
    den = GaussianDenoiser(m, s)
    g = torch.Generator().manual_seed(seed)
    rows = []
    for name, k in [("ode", 0), ("hybrid k=1", 1), ("hybrid k=5", 5), ("ancestral", steps)]:
        x = sigmas[0] * torch.randn(samples, 1, generator=g, dtype=torch.float64)
        out = hybrid_sample(den, x, sigmas.double(), stochastic_steps=k, generator=g)
        ref = exact_moments(sigmas, m, s, k)
        emp_mean, emp_std = float(out.sample.mean()), float(out.sample.std())
        rows.append(
            {
                "sampler": name,
                "k": k,
                "mean": emp_mean,
                "mean_exact": ref.mean,
                "std": emp_std,
                "std_exact": ref.std,
                "std_rel_err": abs(emp_std - ref.std) / ref.std,
                "data_std": s,
            }
        )
    return rows


def _selfcheck(args: argparse.Namespace) -> int:
    rows = selfcheck_rows(args.samples, args.steps, args.seed)
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"x0 ~ N(0.3, 0.5²), Karras {args.steps} steps σ ∈ [0.002, 80], {args.samples} samples")
    print(f"{'sampler':<12} {'mean':>8} {'exact':>8} {'std':>8} {'exact':>8} {'rel.err':>8}")
    for r in rows:
        print(
            f"{r['sampler']:<12} {r['mean']:8.4f} {r['mean_exact']:8.4f} {r['std']:8.4f} "
            f"{r['std_exact']:8.4f} {r['std_rel_err']:8.2%}"
        )
    worst = max(r["std_rel_err"] for r in rows)
    ok = worst < 0.02
    print(f"{'PASS' if ok else 'FAIL'}: worst std error {worst:.2%} (tolerance 2%)")
    return 0 if ok else 1
