"""Evaluation batches in forked worker processes (`env.workers`), for CPUs whose cores one process does not fill.

A closed-loop call of the tiny policy is many small convolutions; two torch threads on 2 cores do not halve its
time, two single-thread processes nearly do: on the 2-core test machine two 1-thread workers evaluated 1.5× the
chains per second of one 2-thread process (docs/design.md §12, "Evaluation cost"). Each worker is a
`fork` of this process — the policy, the environment plug-in and the controller factory are inherited, nothing is
pickled but each batch's index and its result — with `torch threads // workers` threads of its own.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable
from typing import Any, TypeVar

import torch

T = TypeVar("T")

_JOB: Callable[[int], Any] | None = None  # the running map's function, inherited by the forked workers
_SLOT = 0  # this process's worker number (0 in the parent)


def _init_worker(threads: int, counter: Any) -> None:
    global _SLOT
    torch.set_num_threads(threads)
    with counter.get_lock():
        _SLOT, counter.value = counter.value, counter.value + 1


def worker_slot() -> int:
    """0, 1, … for the workers of a running `map_batches` (0 in the parent): e.g. a progress bar's line, which no
    two batches running at the same time share."""
    return _SLOT


def _run(i: int) -> Any:
    assert _JOB is not None  # set before the pool forks
    return _JOB(i)


def resolve_workers(workers: int, n: int) -> int:
    """The processes `workers` asks for `n` batches: 0 = auto, one per torch thread on a CPU policy and 1 once CUDA
    is initialised (a GPU batches every chain in one call); never more than `n`."""
    if workers == 0:
        cuda = torch.cuda.is_available() and torch.cuda.is_initialized()
        workers = 1 if cuda else torch.get_num_threads()
    return max(1, min(workers, n))


def map_batches(fn: Callable[[int], T], n: int, workers: int, key: str = "env.workers") -> list[T]:
    """[fn(0), …, fn(n − 1)]: in this process when `workers` resolves to 1 (`resolve_workers`), else in that many
    forked processes with max(1, torch threads // workers) threads each; the results in order either way. A
    worker's exception is re-raised here. CUDA does not survive a fork: `workers` > 1 with CUDA initialised raises,
    naming `key`."""
    global _JOB
    if workers < 0:
        raise ValueError(f"{key} must be >= 0 (0: one per torch thread on CPU), got {workers}")
    workers = resolve_workers(workers, n)
    if workers == 1:
        return [fn(i) for i in range(n)]
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        raise ValueError(f"{key}={workers} forks worker processes, which CUDA does not survive: use {key}=1 with a "
                         "GPU policy (it batches every chain in one call instead)")  # fmt: skip
    if "fork" not in multiprocessing.get_all_start_methods():
        raise ValueError(f"{key}={workers} needs the 'fork' start method, which this platform lacks; use {key}=1")
    threads = max(1, torch.get_num_threads() // workers)
    _JOB = fn
    try:
        ctx = multiprocessing.get_context("fork")
        with ctx.Pool(workers, initializer=_init_worker, initargs=(threads, ctx.Value("i", 0))) as pool:
            return pool.map(_run, range(n), chunksize=1)
    finally:
        _JOB = None
