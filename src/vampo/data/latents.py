"""Latent cache (docs/interfaces.md): VAE latents of dataset windows, stored once, read lazily.

Layout of a cache folder:
    meta.json                  {"format": 1, "num_windows", "shard_size", "keys", "source": {...}}
    shard_00000.safetensors    stacked tensors of windows [0, shard_size): `latents` (n, F, C, h, w) (× the
                               VAE scaling factor), optional `latents_gripper`, `lang_emb` (n, D), `actions`
                               (n, K, 7), `robot_obs` (n, 15), `frame`/`episode` (n,); strings (`task`, `lang`)
                               in the safetensors metadata as JSON lists.
Shards are written to a temporary name and renamed, so an interrupted `vampo encode` resumes at the first
missing shard with no torn files. Items of `LatentDataset` carry the per-window slices of those keys.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file
from torch import Tensor
from torch.utils.data import Dataset

log = logging.getLogger(__name__)

META = "meta.json"
TENSOR_KEYS = ("latents", "latents_gripper", "lang_emb", "actions", "robot_obs", "frame", "episode")
STRING_KEYS = ("task", "lang")
REQUIRED_KEYS = ("latents", "lang_emb", "actions")


def shard_name(i: int) -> str:
    return f"shard_{i:05d}.safetensors"


def write_shard(folder: Path, index: int, items: dict[str, Tensor], strings: dict[str, list[str]]) -> Path:
    """Atomically write one shard of stacked window tensors (+ string lists in the metadata)."""
    missing = [k for k in REQUIRED_KEYS if k not in items]
    if missing:
        raise ValueError(f"latent shard {index} is missing required key(s) {missing}")
    n = {int(v.shape[0]) for v in items.values()} | {len(v) for v in strings.values()}
    if len(n) != 1:
        raise ValueError(f"latent shard {index}: keys disagree on the number of windows ({sorted(n)})")
    path = folder / shard_name(index)
    tmp = folder / (shard_name(index) + ".tmp")
    save_file(
        {k: v.detach().cpu().contiguous() for k, v in items.items()},
        str(tmp),
        metadata={k: json.dumps(v) for k, v in strings.items()},
    )
    os.replace(tmp, path)
    return path


class LatentDataset(Dataset):
    """Read a latent cache folder; item i is a dict of the window's tensors and strings (lazy, per shard)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        meta_path = self.path / META
        if not meta_path.is_file():
            raise FileNotFoundError(f"not a latent cache (no {META}): {self.path}")
        try:
            self.meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{meta_path}: not valid JSON: {e}") from e
        for k in ("num_windows", "shard_size"):
            if not isinstance(self.meta.get(k), int):
                raise ValueError(f"{meta_path}: missing or non-integer key {k!r}")
        if not self.meta.get("complete", False):
            raise ValueError(f"{self.path}: latent cache is incomplete (run `vampo encode --resume` to finish it)")
        self.n = self.meta["num_windows"]
        self.shard_size = self.meta["shard_size"]
        num_shards = -(-self.n // self.shard_size)
        for i in range(num_shards):
            if not (self.path / shard_name(i)).is_file():
                raise FileNotFoundError(f"latent cache shard missing: {self.path / shard_name(i)}")
        self._open: dict[int, tuple[Any, dict[str, list[str]]]] = {}

    def __len__(self) -> int:
        return self.n

    def _shard(self, i: int):
        if i not in self._open:
            f = safe_open(str(self.path / shard_name(i)), framework="pt")
            md = f.metadata() or {}
            self._open[i] = (f, {k: json.loads(v) for k, v in md.items() if k in STRING_KEYS})
        return self._open[i]

    def keys(self) -> list[str]:
        f, strings = self._shard(0)
        return list(f.keys()) + list(strings)

    def __getitem__(self, idx: int) -> dict[str, Any]:
        if not -self.n <= idx < self.n:
            raise IndexError(f"window {idx} out of range for a latent cache of {self.n}")
        idx %= self.n
        f, strings = self._shard(idx // self.shard_size)
        j = idx % self.shard_size
        item: dict[str, Any] = {k: f.get_slice(k)[j] for k in f.keys()}
        for k, v in strings.items():
            item[k] = v[j]
        item["index"] = idx
        return item

    def __getstate__(self) -> dict[str, Any]:  # safe_open handles do not pickle (DataLoader workers)
        state = self.__dict__.copy()
        state["_open"] = {}
        return state


def collate_latents(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack tensor keys (leading batch dim), keep strings as lists."""
    out: dict[str, Any] = {}
    for k in items[0]:
        vals = [it[k] for it in items]
        out[k] = torch.stack(vals) if isinstance(vals[0], Tensor) else vals
    return out


def encode_windows(
    windows: Dataset,
    encode_frames: Callable[[Tensor], Tensor],
    out: str | Path,
    shard_size: int = 256,
    batch_size: int = 16,
    gripper: bool = True,
    resume: bool = False,
    source: dict[str, Any] | None = None,
    progress: Callable[[Iterable], Iterable] | None = None,
) -> Path:
    """Encode every window of a `CalvinWindows`-like dataset into a latent cache at `out`.

    `encode_frames(uint8 (N, F, H, W, 3)) -> (N, F, C, h, w)` scaled latents (the VAE, resizing included).
    With `resume`, complete shards already in `out` are kept; the source description must match.
    """
    out = Path(out)
    n = len(windows)
    if n == 0:
        raise ValueError("the dataset has no windows to encode")
    meta_path = out / META
    meta = {"format": 1, "num_windows": n, "shard_size": shard_size, "source": source or {}, "complete": False}
    if meta_path.is_file():
        old = json.loads(meta_path.read_text())
        same = {k: old.get(k) for k in ("num_windows", "shard_size", "source")} == {
            k: meta[k] for k in ("num_windows", "shard_size", "source")
        }
        if not resume:
            raise ValueError(f"{out} already holds a latent cache; pass --resume to continue it or pick a new --out")
        if not same:
            raise ValueError(
                f"{meta_path}: cannot resume, the stored source/num_windows/shard_size differ from this run"
            )
    out.mkdir(parents=True, exist_ok=True)
    meta_path.write_text(json.dumps(meta, indent=2))
    num_shards = -(-n // shard_size)
    todo = [s for s in range(num_shards) if not (out / shard_name(s)).is_file()]
    for stale in out.glob("*.tmp"):
        stale.unlink()
    bar = progress(todo) if progress is not None else todo
    for s in bar:
        lo, hi = s * shard_size, min(n, (s + 1) * shard_size)
        cols: dict[str, list] = {}
        for b0 in range(lo, hi, batch_size):
            items = [windows[i] for i in range(b0, min(hi, b0 + batch_size))]
            static = torch.stack([torch.as_tensor(it["rgb_static"]) for it in items])  # (N, F, H, W, 3) uint8
            cols.setdefault("latents", []).append(encode_frames(static).float().cpu())
            if gripper:
                grip = torch.stack([torch.as_tensor(it["rgb_gripper"]) for it in items])  # (N, F, h, w, 3)
                cols.setdefault("latents_gripper", []).append(encode_frames(grip).float().cpu())
            for k in ("lang_emb", "actions", "robot_obs"):
                cols.setdefault(k, []).append(
                    torch.stack([torch.as_tensor(it[k], dtype=torch.float32) for it in items])
                )
            for k in ("frame", "episode"):
                if k in items[0]:
                    cols.setdefault(k, []).append(torch.tensor([int(it[k]) for it in items], dtype=torch.int64))
            for k in STRING_KEYS:
                cols.setdefault(k, []).extend(str(it.get(k, "")) for it in items)
        tensors = {k: torch.cat(v) for k, v in cols.items() if k not in STRING_KEYS}
        write_shard(out, s, tensors, {k: cols[k] for k in STRING_KEYS})
    meta["complete"] = True
    with safe_open(str(out / shard_name(0)), framework="pt") as f:
        meta["keys"] = sorted(f.keys()) + list(STRING_KEYS)
    meta_path.write_text(json.dumps(meta, indent=2))
    return out


def open_latents(path: str | None, stage: str) -> LatentDataset:
    """The latent cache a stage trains on; the error names the stage's empty `latents` key."""
    if not path:
        raise ValueError(f"{stage} config key 'latents' is empty: give the latent cache folder")
    return LatentDataset(path)


def split_heldout(dataset: Any, heldout_latents: str | None, heldout: int) -> tuple[int, Any, list[int]]:
    """(train_n, eval_ds, held): a separate held-out cache (its first `heldout` windows; all when 0), or the
    last `heldout` windows of `dataset` kept out of training."""
    n = len(dataset)
    if heldout_latents:
        eval_ds = LatentDataset(heldout_latents)
        return n, eval_ds, list(range(min(heldout, len(eval_ds)) if heldout else len(eval_ds)))
    if heldout >= n:
        raise ValueError(f"heldout={heldout} leaves no training windows out of {n}")
    return n - heldout, dataset, list(range(n - heldout, n))
