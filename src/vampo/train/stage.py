"""What every training stage does around its loop, single-process or under torchrun (docs/design.md §11).

    with stage_run(out, STAGE, cfg, cfg.loop, resume) as sr:   # join the job, agree on the run folder
        data = sr.shard(range(n))                                # this rank's windows
        trainer = Trainer(cfg.loop, model, run=sr.run, info=sr.info)
        trainer.fit(...)
        if sr.info.is_main: model.save_pretrained(out / ...)    # rank 0 writes; the others wait at the exit

The exit barrier keeps every rank in the job until rank 0 has written; a rank leaving on an error skips it (the
others then fail in their next collective, after `loop.dist_timeout_s` at most, or torchrun stops them).
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import torch

from vampo.train.config import LoopConfig, resolve_device
from vampo.train.distributed import DistInfo, collective, init_distributed, shutdown_distributed
from vampo.train.loop import torch_threads
from vampo.train.run_folder import RunFolder


@dataclasses.dataclass(frozen=True)
class StageRun:
    """This process's place in the job, its device, and the stage's run folder (writes are no-ops off rank 0)."""

    info: DistInfo
    device: torch.device
    run: RunFolder

    def shard(self, indices: Sequence[int]) -> list[int]:
        """This rank's share of `indices`: rank r takes every world-th from r (disjoint, together all of them)."""
        items = list(indices)
        part = items[self.info.rank :: self.info.world_size]
        if not part:
            raise ValueError(f"{len(items)} training windows cannot be shared by {self.info.world_size} ranks: "
                             "every rank needs at least one")  # fmt: skip
        return part


@contextlib.contextmanager
def stage_run(out: str | Path, stage: str, cfg: Any, loop: LoopConfig, resume: bool = False) -> Iterator[StageRun]:
    """Join the torchrun job (if any), open the run folder (every rank agrees it opened), set the threads."""
    loop.validate(stage)
    wants_cuda = resolve_device(loop.device).type == "cuda"
    info = init_distributed("cuda" if wants_cuda else "cpu", loop.dist_timeout_s)
    finished = False
    try:
        device = resolve_device(loop.device, info.local_rank, info.enabled)
        info = dataclasses.replace(info, device=str(device) if device.type == "cuda" else "cpu")
        # The run folder first (a wrong --out fails before minutes of loading), and on every rank or none.
        run = collective(info, lambda: RunFolder(out, stage, cfg, resume=resume, main=info.is_main,
                                                 tensorboard=loop.tensorboard, wandb=loop.wandb,
                                                 exempt=loop.resume_exempt()))  # fmt: skip
        with run, torch_threads(loop.threads):
            yield StageRun(info, device, run)
        finished = True
    finally:
        shutdown_distributed(barrier=finished)
