"""The gradient all-reduce under 2-rank gloo: the mean over ranks, written into each `p.grad` in place, in
buckets (no flat copy of the model), missing gradients counted as zero."""

from __future__ import annotations

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from vampo.train.distributed import DistInfo, average_gradients, param_sync_max_diff


def _worker(rank: int, init: str, out: dict) -> None:
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=2)
    try:
        info = DistInfo(rank=rank, world_size=2)
        torch.manual_seed(0)  # the same parameters on both ranks
        params = [torch.nn.Parameter(torch.randn(n)) for n in (3, 1000, 5, 7)]
        for i, p in enumerate(params[:3]):  # the last one has no gradient on either rank
            p.grad = torch.full_like(p, float(rank + 1) * (i + 1))
        ptrs = [p.grad.data_ptr() for p in params[:3]]
        average_gradients(params, info, bucket_bytes=64)  # tiny buckets: several collectives, one big tensor alone
        out[rank] = {
            "in_place": [p.grad.data_ptr() for p in params[:3]] == ptrs,
            "means": [float(p.grad.mean()) for p in params],
            "spread": [float(p.grad.max() - p.grad.min()) for p in params],
            "sync": param_sync_max_diff(params, info),
        }
    finally:
        dist.destroy_process_group()


def test_all_reduce_averages_in_place_over_two_gloo_ranks(tmp_path):
    out = mp.Manager().dict()
    mp.spawn(_worker, args=(f"file://{tmp_path / 'rendezvous'}", out), nprocs=2, join=True)
    for rank in (0, 1):
        r = out[rank]
        assert r["in_place"]
        assert r["means"] == [1.5, 3.0, 4.5, 0.0]  # mean of (1, 2)·(i + 1); zeros where no rank had a gradient
        assert r["spread"] == [0.0, 0.0, 0.0, 0.0]
        assert r["sync"] == 0.0
