import os

import pytest
import torch

from vampo.envs.parallel import map_batches, resolve_workers, worker_slot


def test_results_in_order_from_other_processes_with_their_own_threads():
    parent = os.getpid()
    with_threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        out = map_batches(lambda i: (i * i, os.getpid() != parent, torch.get_num_threads(), os.getpid(),
                                     worker_slot()), 5, workers=2)  # fmt: skip
    finally:
        torch.set_num_threads(with_threads)
    assert [r[0] for r in out] == [0, 1, 4, 9, 16]
    assert all(r[1] for r in out) and {r[2] for r in out} == {1}  # forked, 2 threads // 2 workers each
    slot_of = {}  # each worker process keeps one slot, of 0 and 1, and no two workers share one
    for *_, pid, slot in out:
        assert slot_of.setdefault(pid, slot) == slot
    assert set(slot_of.values()) <= {0, 1} and len(set(slot_of.values())) == len(slot_of)
    assert worker_slot() == 0  # the parent


def test_one_worker_runs_here_and_errors_come_back():
    parent = os.getpid()
    assert map_batches(lambda i: os.getpid() == parent, 3, workers=1) == [True] * 3

    def boom(i: int) -> int:
        if i == 1:
            raise RuntimeError("batch 1 failed")
        return i

    with pytest.raises(RuntimeError, match="batch 1 failed"):
        map_batches(boom, 3, workers=2)
    with pytest.raises(ValueError, match="env.workers must be >= 0"):
        map_batches(boom, 3, workers=-1)


def test_auto_is_one_worker_per_thread_and_never_more_than_batches():
    with_threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        assert resolve_workers(0, 5) == 2 and resolve_workers(0, 1) == 1 and resolve_workers(3, 2) == 2
    finally:
        torch.set_num_threads(with_threads)
