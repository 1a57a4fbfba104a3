"""Measuring the memory a piece of code needs without running it: fake tensors and a live-bytes tracker.

`vampo plan` (docs/design.md §14) builds a stage's models on the meta device and runs the stage's own forward and
backward code on *fake* tensors (torch's `FakeTensorMode`: shapes, dtypes and strides, no storage, no arithmetic),
so a 1.5 B-parameter UNet at paper batch sizes costs seconds of CPU and no memory. `LiveBytes` records every storage
the ops create and frees it when the last reference dies, which is what a CUDA allocator sees: the largest sum of
live bytes of a phase is its peak (`torch.cuda.max_memory_allocated` minus the allocator's 512-byte rounding and
fragmentation, and minus cuDNN/cuBLAS workspaces, which no tensor holds). It works on real tensors too
(benchmarks/gpu_check.py compares the two on a GPU).

The fake tensors live on the CPU, where autocast runs norms, softmax and upsampling in the low precision; CUDA's
autocast runs them in float32. `cuda_autocast_float32` casts their inputs up, so the saved tensors have CUDA's dtypes.
"""

from __future__ import annotations

import contextlib
import weakref
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_map_only

try:  # torch's fake tensors (what torch.compile traces with); present in every torch this package supports
    from torch._subclasses import fake_tensor as _fake_tensor
    from torch._subclasses.fake_tensor import FakeTensor, FakeTensorMode
except ImportError as e:  # pragma: no cover - a torch without them cannot plan
    raise ImportError(f"vampo plan needs torch's FakeTensorMode (torch._subclasses.fake_tensor): {e}") from e

# Fake mode keeps the values of `torch.tensor(...)` results up to this many elements ("constants"), so that code
# reading a schedule's values (the samplers check σ > 0, strictly decreasing, ending in 0) runs on fake tensors;
# torch's own limit is 1. Big tensors come from factories (empty, randn), which never carry values.
CONSTANT_NUMEL = 256

# Functions CUDA's autocast runs in float32 (its "fp32" list) that CPU autocast leaves in the low precision, among
# those the UNet, VAE, Video Former and AGM call (attention is SDPA, whose CPU and CUDA autocast agree).
CUDA_FLOAT32 = ("group_norm", "layer_norm", "interpolate", "softmax", "log_softmax")
_LOW = (torch.float16, torch.bfloat16)


@contextlib.contextmanager
def cuda_autocast_float32() -> Iterator[None]:
    """Inside, under CPU autocast, `F.<CUDA_FLOAT32>` run in float32 with their inputs cast up, as on CUDA.

    The functions of `torch.nn.functional` are swapped for the duration (and restored), not intercepted by a
    torch-function mode: gradient checkpointing recomputes inside backward, where no such mode is active, and the
    recomputed tensors must have the dtypes of the first forward.
    """
    originals = {name: getattr(F, name) for name in CUDA_FLOAT32}

    def up(fn: Callable) -> Callable:
        def run(*args, **kwargs):
            if torch.is_autocast_enabled("cpu"):
                args, kwargs = tree_map_only(Tensor, lambda t: t.float() if t.dtype in _LOW else t, (args, kwargs))
            return fn(*args, **kwargs)

        return run

    try:
        for name, fn in originals.items():
            setattr(F, name, up(fn))
        yield
    finally:
        for name, fn in originals.items():
            setattr(F, name, fn)


_aten = torch.ops.aten
# Ops that never make a storage, skipped at once: `.device` (half of all calls: a fake tensor's is dispatched) and
# the views that are always views. Not `to`, `reshape`, `contiguous`: their schemas alias, but they copy when needed.
_NO_STORAGE = frozenset({
    torch.ops.prim.device.default, _aten.view.default, _aten.t.default, _aten.unsqueeze.default,
    _aten.transpose.int, _aten.permute.default, _aten.expand.default, _aten.slice.Tensor, _aten.select.int,
    _aten.squeeze.dim, _aten.as_strided.default, _aten.detach.default, _aten.alias.default, _aten.split.Tensor,
    _aten.split_with_sizes.default, _aten.unbind.int,
})  # fmt: skip


class LiveBytes(TorchDispatchMode):
    """Bytes of the storages created by the ops run inside it: live now, at the peak, and the timeline.

    A storage counts once however many views share it; one the op received (an in-place op, a view of an input) is
    not new. Each storage is freed, in the count, when the last reference to it dies.
    """

    def __init__(self) -> None:
        super().__init__()
        self.live = 0
        self.peak = 0
        self.events: list[tuple[int, int]] = []  # (storage serial, +bytes at creation / −bytes when freed)
        self._serial: dict[int, int] = {}  # id(storage) → serial, live storages only
        self._refs: dict[int, weakref.ref] = {}
        self._next = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        if func in _NO_STORAGE:
            return out
        for t in self._fresh(func, out, args, kwargs):
            st = t.untyped_storage()
            if id(st) not in self._serial:
                self._track(st)
        return out

    @staticmethod
    def _fresh(func, out, args, kwargs) -> list[Tensor]:
        """The outputs whose storage none of the inputs has (views, in-place results and no-op casts are not new).

        By storage, not by the op's schema: `to`, `reshape`, `contiguous` may or may not copy, `_unsafe_view` is a
        view its schema does not mark.
        """
        outs = _tensors_in(out)
        if not outs:
            return outs
        given = {id(t.untyped_storage()) for t in _tensors_in((args, kwargs))}
        return [t for t in outs if id(t.untyped_storage()) not in given]

    def _track(self, st: torch.UntypedStorage) -> None:
        key, serial, n = id(st), self._next, st.nbytes()
        self._next += 1

        def freed(_: weakref.ref, key: int = key, serial: int = serial, n: int = n) -> None:
            self.live -= n
            self.events.append((serial, -n))
            self._serial.pop(key, None)
            self._refs.pop(key, None)

        self._serial[key] = serial
        self._refs[key] = weakref.ref(st, freed)
        self.live += n
        self.peak = max(self.peak, self.live)
        self.events.append((serial, n))

    def serials(self, tensors: Iterable[Tensor]) -> set[int]:
        """Serials of the (live, tracked) storages behind `tensors`."""
        keys = (id(t.untyped_storage()) for t in tensors)
        return {self._serial[k] for k in keys if k in self._serial}

    def peak_without(self, serials: set[int]) -> int:
        """The peak of the timeline with the storages `serials` left out (e.g. parameter gradients)."""
        live = peak = 0
        for s, d in self.events:
            if s not in serials:
                live += d
                peak = max(peak, live)
        return peak


def _tensors_in(obj: object) -> list[Tensor]:
    """The tensors in an op's arguments or results (nested tuples, lists and dicts): a cheap pytree flatten."""
    if isinstance(obj, Tensor):
        return [obj]
    out: list[Tensor] = []
    if isinstance(obj, tuple | list):
        for o in obj:
            if isinstance(o, Tensor):
                out.append(o)
            elif isinstance(o, tuple | list | dict):
                out += _tensors_in(o)
    elif isinstance(obj, dict):
        out += _tensors_in(list(obj.values()))
    return out


def _fake(mode: FakeTensorMode, t: Tensor, device: torch.device) -> Tensor:
    # FakeTensor's constructor is how torch itself makes a fake tensor on a chosen device from a meta one.
    return FakeTensor(mode, torch.empty(t.shape, dtype=t.dtype, device="meta"), device)


class FakeRun:
    """Fake CPU tensors for modules built on the meta device, and per-phase peak measurement."""

    def __init__(self) -> None:
        # Real (non-fake) inputs are refused: a stray real tensor would mean the measurement left the fake world.
        self.mode = FakeTensorMode()
        self.device = torch.device("cpu")

    def adopt(self, *modules: nn.Module) -> None:
        """Replace every parameter and buffer of `modules` (meta tensors) by fake CPU tensors, ties kept."""
        memo: dict[int, Tensor] = {}
        originals: list[Tensor] = []  # alive until the end, so that no id in `memo` is reused by a new tensor
        for module in modules:
            for m in module.modules():
                for slot in (m._parameters, m._buffers):
                    for name, t in list(slot.items()):
                        if t is None or isinstance(t, FakeTensor):  # already adopted (a module shared by two)
                            continue
                        if id(t) not in memo:
                            fake = _fake(self.mode, t, self.device)
                            memo[id(t)] = nn.Parameter(fake, t.requires_grad) if isinstance(t, nn.Parameter) else fake
                            originals.append(t)
                        slot[name] = memo[id(t)]

    @contextlib.contextmanager
    def active(self) -> Iterator[None]:
        """Inside: tensor factories make fake tensors, and CPU autocast follows CUDA's float32 list."""
        old = _fake_tensor.CONSTANT_NUMEL_LIMIT
        _fake_tensor.CONSTANT_NUMEL_LIMIT = max(old, CONSTANT_NUMEL)
        try:
            with self.mode, cuda_autocast_float32():
                yield
        finally:
            _fake_tensor.CONSTANT_NUMEL_LIMIT = old

    def measure(self, fn: Callable[[], object], grads_of: Sequence[nn.Parameter] = ()) -> Measured:
        """What the storages created by fn's ops need: peaks without and with the gradients fn leaves in
        `grads_of` (set back to None afterwards), the bytes still live at the end, and fn's result (kept alive)."""
        tracker = LiveBytes()
        with tracker:
            result = fn()
        grads = tracker.serials(p.grad for p in grads_of if p.grad is not None)
        grad_bytes = sum(d for s, d in tracker.events if s in grads and d > 0)  # all alive now
        out = Measured(tracker.peak_without(grads), tracker.peak, tracker.live - grad_bytes, result)
        for p in grads_of:
            p.grad = None
        return out


@dataclass
class Measured:
    """One measured call: peak bytes without and with the parameter gradients, bytes left live, its result."""

    peak: int
    peak_with_grads: int
    kept: int
    result: object
