"""torch.distributed plumbing of the training chassis: process group, rank-dependent seeds, reductions, gradient sync.

Gradients are averaged once per optimizer step, after all of its backward passes (what DDP does, without its
per-forward hooks), so any number of forward/backward calls per step works, including the group-shared first step
and several stochastic steps. The all-reduce runs over buckets of `BUCKET_BYTES` and writes back into `p.grad` in
place: the extra memory is one bucket, not a flat copy of every gradient (1.5 B parameters: 25 MB, not 12 GB).
Launch any training stage with `torchrun --nproc_per_node N -m vampo STAGE ...`: gloo on CPU, NCCL on GPUs.
"""

from __future__ import annotations

import datetime
import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TypeVar

import torch
import torch.distributed as dist
from torch import Tensor, nn

log = logging.getLogger(__name__)

T = TypeVar("T")

# Gradient bytes all-reduced per collective (DDP's default bucket size).
BUCKET_BYTES = 25 * 2**20


@dataclass(frozen=True)
class DistInfo:
    """Where this process sits in the job."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: str = "cpu"  # where collectives run (NCCL needs CUDA tensors)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed(device: str = "cpu", timeout_s: float = 3600.0) -> DistInfo:
    """Join the torchrun job when WORLD_SIZE > 1 (gloo on CPU, NCCL on CUDA); a single process otherwise.

    `timeout_s` bounds every collective: the other ranks wait that long while rank 0 alone writes a checkpoint
    (17 GB at SVD scale) or evaluates; torch's default is 10 minutes.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if not dist.is_initialized():
        backend = "nccl" if device.startswith("cuda") else "gloo"
        if backend == "nccl":
            torch.cuda.set_device(local)
        dist.init_process_group(backend=backend, timeout=datetime.timedelta(seconds=timeout_s))
        log.info("joined process group: rank %d of %d (%s)", rank, world, backend)
    coll_device = f"cuda:{local}" if device.startswith("cuda") else "cpu"
    return DistInfo(rank=rank, world_size=world, local_rank=local, device=coll_device)


def shutdown_distributed(barrier: bool = True) -> None:
    """Leave the process group; `barrier` first, so that no rank tears down its gloo pairs and exits while
    another still works (without it, 2 of 50 two-rank CPU torchrun runs aborted with "terminate called without
    an active exception"). Pass barrier=False when leaving on an error, where the other ranks may never come."""
    if not dist.is_initialized():
        return
    if barrier:
        dist.barrier()
    dist.destroy_process_group()


def collective(info: DistInfo, fn: Callable[[], T]) -> T:
    """`fn()` on every rank; if it raised on any rank, every rank raises (none is left waiting in a collective)."""
    err: BaseException | None = None
    result = None
    try:
        result = fn()
    except Exception as e:  # re-raised below, after the ranks agree
        err = e
    if reduce_float(1.0 if err is not None else 0.0, info, "max") > 0:
        raise err if err is not None else RuntimeError("another rank failed (see its error); stopping this one")
    return result  # type: ignore[return-value]


def rank_seed(seed: int, rank: int, stream: int = 0) -> int:
    """A distinct 63-bit seed per (seed, rank, stream) so ranks never draw the same noise (docs/design.md §7)."""
    return (seed * 1_000_003 + rank * 7_919 + stream * 104_729 + 12_345) % (2**63 - 1)


def all_reduce(t: Tensor, info: DistInfo, op: str = "sum") -> Tensor:
    """All-reduce (sum, max or min) → a tensor on t's device; t itself in a single process."""
    if not info.enabled:
        return t
    ops = {"sum": dist.ReduceOp.SUM, "max": dist.ReduceOp.MAX, "min": dist.ReduceOp.MIN}
    buf = t.to(info.device).clone()
    dist.all_reduce(buf, op=ops[op])
    return buf.to(t.device)


def reduce_float(v: float, info: DistInfo, op: str = "mean") -> float:
    """A Python number reduced over ranks: mean, sum, max or min."""
    if not info.enabled:
        return v
    out = float(all_reduce(torch.tensor([v], dtype=torch.float64), info, "sum" if op == "mean" else op).item())
    return out / info.world_size if op == "mean" else out


def all_gather_cat(t: Tensor, info: DistInfo) -> Tensor:
    """Concatenate equally-shaped tensors of all ranks along dim 0 (rank order)."""
    if not info.enabled:
        return t
    src = t.to(info.device).contiguous()
    parts = [torch.empty_like(src) for _ in range(info.world_size)]
    dist.all_gather(parts, src)
    return torch.cat(parts).to(t.device)


def average_gradients(params: Sequence[nn.Parameter], info: DistInfo, bucket_bytes: int = BUCKET_BYTES) -> None:
    """Mean of the gradients over ranks, in place in each `p.grad` (a missing gradient counts as zero)."""
    if not info.enabled:
        return
    bucket: list[Tensor] = []
    size = 0
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
        if bucket and (p.grad.dtype != bucket[0].dtype or p.grad.device != bucket[0].device):
            _reduce_bucket(bucket, info)
            bucket, size = [], 0
        bucket.append(p.grad)
        size += p.grad.numel() * p.grad.element_size()
        if size >= bucket_bytes:
            _reduce_bucket(bucket, info)
            bucket, size = [], 0
    if bucket:
        _reduce_bucket(bucket, info)


def _reduce_bucket(grads: list[Tensor], info: DistInfo) -> None:
    """All-reduce a bucket of gradients and write the mean back into each tensor."""
    if len(grads) == 1 and grads[0].is_contiguous() and str(grads[0].device) == str(torch.device(info.device)):
        dist.all_reduce(grads[0], op=dist.ReduceOp.SUM)  # a tensor of a bucket's size: reduced where it lies
        grads[0].div_(info.world_size)
        return
    flat = torch.cat([g.reshape(-1) for g in grads]).to(info.device)
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    flat /= info.world_size
    off = 0
    for g in grads:
        n = g.numel()
        g.copy_(flat[off : off + n].view_as(g))
        off += n


def broadcast_parameters(module: nn.Module, info: DistInfo) -> None:
    """Make every rank start from rank 0's weights (and buffers)."""
    if not info.enabled:
        return
    with torch.no_grad():
        for t in list(module.parameters()) + list(module.buffers()):
            dist.broadcast(t.data, src=0)


def param_sync_max_diff(params: Sequence[nn.Parameter], info: DistInfo) -> float:
    """max |θ_rank − θ_rank0| over ranks and parameters (0 when the ranks stayed in sync)."""
    if not info.enabled:
        return 0.0
    worst = 0.0
    for p in params:  # one parameter at a time: no flat copy of the model
        t = p.detach().to(info.device)
        ref = t.clone()
        dist.broadcast(ref, src=0)
        worst = max(worst, float((t - ref).abs().max()) if t.numel() else 0.0)
    return reduce_float(worst, info, "max")
