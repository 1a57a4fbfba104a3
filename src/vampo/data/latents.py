"""Latent cache (docs/interfaces.md): VAE latents of dataset windows, stored once, read lazily.

Layout of a cache folder:
    meta.json                  {"format": 1, "num_windows", "shard_size", "keys", "source": {...}}
    shard_00000.safetensors    stacked tensors of windows [0, shard_size): `latents` (n, F, C, h, w) (× the
                               VAE scaling factor), optional `latents_gripper`, `lang_emb` (n, D), `actions`
                               (n, K, 7), `robot_obs` (n, 15), `frame`/`episode` (n,); strings (`task`, `lang`)
                               in the safetensors metadata as JSON lists.
Shards are written to a temporary name and renamed, so an interrupted `vampo encode` resumes at the first
missing shard with no torn files; `--resume` still opens and checks every shard it keeps (keys, window count)
and encodes a bad one again. Windows are validated before they are cached (`_check_window`), so a bad
dataset fails `vampo encode`, not training. Items of `LatentDataset` carry the per-window slices of those keys.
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


def _shard_windows(n: int, shard_size: int, i: int) -> int:
    """Windows in shard i of a cache of n windows."""
    return min(shard_size, n - i * shard_size)


def _shard_problem(f: Any, n: int, keys: set[str] | None = None) -> str | None:
    """Why an open shard is not a shard of `n` windows (with exactly `keys`, when given), or None if it is."""
    md = f.metadata() or {}
    found = set(f.keys()) | {k for k in STRING_KEYS if k in md}
    if keys is not None and found != keys:
        return f"holds keys {sorted(found)}, expected {sorted(keys)}"
    missing = [k for k in REQUIRED_KEYS if k not in found]
    if missing:
        return f"is missing required key(s) {missing}"
    for k in sorted(f.keys()):
        shape = f.get_slice(k).get_shape()
        if not shape or shape[0] != n:
            return f"key {k!r} has shape {tuple(shape)}, expected {n} windows"
    for k in STRING_KEYS:
        if k in md:
            try:
                v = json.loads(md[k])
            except json.JSONDecodeError as e:
                return f"metadata {k!r} is not valid JSON ({e})"
            if not isinstance(v, list) or len(v) != n:
                return f"metadata {k!r} is not a list of {n} strings"
    return None


def _open_shard(path: Path) -> Any:
    """`safe_open` of a shard; a torn or foreign file is a ValueError naming it."""
    try:
        return safe_open(str(path), framework="pt")
    except Exception as e:  # safetensors raises its own error type (SafetensorError) for torn/invalid files
        raise ValueError(f"{path}: not a readable safetensors shard ({e})") from e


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
        self.meta = _read_meta(meta_path)
        for k in ("num_windows", "shard_size"):
            v = self.meta.get(k)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{meta_path}: key {k!r} must be a positive integer, got {v!r}")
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
            path = self.path / shard_name(i)
            f = _open_shard(path)
            problem = _shard_problem(f, _shard_windows(self.n, self.shard_size, i))
            if problem:
                raise ValueError(f"{path}: {problem} (re-encode it with `vampo encode --resume`)")
            md = f.metadata() or {}
            self._open[i] = (f, {k: json.loads(v) for k, v in md.items() if k in STRING_KEYS})
        return self._open[i]

    def keys(self) -> list[str]:
        f, strings = self._shard(0)
        return list(f.keys()) + list(strings)

    def strings(self, key: str) -> list[str]:
        """String key `key` (`task`, `lang`) of every window, from the shards' metadata (no tensor is read)."""
        if key not in STRING_KEYS:
            raise ValueError(f"{self.path}: {key!r} is not a string key of a latent cache ({list(STRING_KEYS)})")
        out: list[str] = []
        for i in range(-(-self.n // self.shard_size)):
            out.extend(self._shard(i)[1].get(key, [""] * _shard_windows(self.n, self.shard_size, i)))
        return out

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


def _read_meta(path: Path) -> dict[str, Any]:
    """The JSON object of a cache's meta.json; errors name the file."""
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid JSON: {e}") from e
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(meta).__name__}")
    return meta


def collate_latents(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack tensor keys (leading batch dim), keep strings as lists."""
    out: dict[str, Any] = {}
    for k in items[0]:
        vals = [it[k] for it in items]
        out[k] = torch.stack(vals) if isinstance(vals[0], Tensor) else vals
    return out


def _window_keys(item: dict[str, Any], gripper: bool) -> set[str]:
    """The shard keys (tensors and string metadata) that windows like `item` are cached under."""
    keys = {"latents", "lang_emb", "actions", *STRING_KEYS}
    if gripper:
        keys.add("latents_gripper")
    return keys | {k for k in ("robot_obs", "frame", "episode") if k in item}


def _scalar(v: Any) -> Any:
    """An int of a 0-d tensor / array / number, else the value itself (for messages)."""
    try:
        return int(v)
    except (TypeError, ValueError, RuntimeError):
        return v


def _where(i: int, item: dict[str, Any]) -> str:
    """'window i (episode e, frame t)' as far as the item tells."""
    at = ", ".join(f"{k} {_scalar(item[k])}" for k in ("episode", "frame") if k in item)
    return f"window {i}" + (f" ({at})" if at else "")


def _check_window(i: int, item: Any, ref: dict[str, Any], gripper: bool) -> None:
    """Raise a ValueError naming window `i` and the key unless it matches `ref` (the first window's keys, shapes)."""
    if not isinstance(item, dict):
        raise ValueError(f"window {i}: expected a dict of arrays, got {type(item).__name__}")
    where = _where(i, item)
    if not ref:
        ref.update(keys=_window_keys(item, gripper), index=i)
    has_obs = "robot_obs" in item
    if has_obs != ("robot_obs" in ref["keys"]):
        raise ValueError(f"{where}: {'has' if has_obs else 'lacks'} key 'robot_obs', unlike window {ref['index']}")
    cams = ("rgb_static", "rgb_gripper") if gripper else ("rgb_static",)
    for k in (*cams, "actions", "lang_emb", *(("robot_obs",) if has_obs else ())):
        if k not in item:
            raise ValueError(f"{where}: missing key {k!r} (has {sorted(item)})")
        try:
            x = torch.as_tensor(item[k])
        except (TypeError, ValueError, RuntimeError) as e:
            raise ValueError(f"{where}: key {k!r} is not a numeric array ({e})") from e
        if k in cams:
            if x.dtype != torch.uint8 or x.ndim != 4 or x.shape[-1] != 3:
                raise ValueError(f"{where}: key {k!r} must be uint8 (F, H, W, 3), got {x.dtype} {tuple(x.shape)}")
        else:
            want = {"actions": "(K, 7)", "lang_emb": "(D,)", "robot_obs": "(15,)"}[k]
            ok = {"actions": x.ndim == 2 and x.shape[-1] == 7, "lang_emb": x.ndim == 1, "robot_obs": x.shape == (15,)}
            if x.is_complex() or not ok[k]:
                raise ValueError(f"{where}: key {k!r} has {x.dtype} shape {tuple(x.shape)}, expected real {want}")
            if not torch.isfinite(x.double()).all():
                raise ValueError(f"{where}: key {k!r} has non-finite values (NaN or inf)")
        shape = ref.setdefault(k, tuple(x.shape))
        if tuple(x.shape) != shape:
            raise ValueError(
                f"{where}: key {k!r} has shape {tuple(x.shape)}, but window {ref['index']} has {shape} "
                "(a cache stacks windows of one shape)"
            )


def _check_latents(z: Any, frames: Tensor, lo: int, hi: int, key: str) -> Tensor:
    """The encoder's output for windows [lo, hi) as float32 on the CPU; not (N, F, C, h, w) or not finite: raise."""
    if not isinstance(z, Tensor) or z.ndim != 5 or tuple(z.shape[:2]) != tuple(frames.shape[:2]):
        got = tuple(z.shape) if isinstance(z, Tensor) else type(z).__name__
        raise ValueError(f"windows {lo}-{hi - 1}: encoding {key} gave {got}, expected (N, F, C, h, w) = "
                         f"({frames.shape[0]}, {frames.shape[1]}, C, h, w)")  # fmt: skip
    if not torch.isfinite(z).all():
        raise ValueError(f"windows {lo}-{hi - 1}: the encoder returned non-finite {key} (NaN or inf)")
    return z.float().cpu()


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
    Every window is checked before it is cached (shapes, dtypes, finite values); errors name the window.
    With `resume`, complete shards already in `out` are kept (each is opened and checked first; a torn or
    mis-shaped one is encoded again); the source description must match.
    """
    out = Path(out)
    n = len(windows)
    if n == 0:
        raise ValueError("the dataset has no windows to encode")
    if shard_size < 1 or batch_size < 1:
        raise ValueError(f"shard_size and batch_size must be >= 1, got {shard_size}, {batch_size}")
    meta_path = out / META
    meta = {"format": 1, "num_windows": n, "shard_size": shard_size, "source": source or {}, "complete": False}
    if meta_path.is_file():
        if not resume:
            raise ValueError(f"{out} already holds a latent cache; pass --resume to continue it or pick a new --out")
        old = _read_meta(meta_path)
        same = {k: old.get(k) for k in ("num_windows", "shard_size", "source")} == {
            k: meta[k] for k in ("num_windows", "shard_size", "source")
        }
        if not same:
            raise ValueError(
                f"{meta_path}: cannot resume, the stored source/num_windows/shard_size differ from this run"
            )
    elif any(out.glob("shard_*.safetensors")):  # shards of unknown origin would be kept as if encoded here
        raise ValueError(f"{out} holds latent shards but no {META}; remove them or pick a new --out")
    ref: dict[str, Any] = {}
    _check_window(0, windows[0], ref, gripper)  # before anything is written; fixes the keys every shard holds
    out.mkdir(parents=True, exist_ok=True)
    meta_path.write_text(json.dumps(meta, indent=2))
    num_shards = -(-n // shard_size)
    todo = []
    for s in range(num_shards):
        path = out / shard_name(s)
        if not path.is_file():
            todo.append(s)
            continue
        try:
            with _open_shard(path) as f:
                problem = _shard_problem(f, _shard_windows(n, shard_size, s), ref["keys"])
        except ValueError as e:
            problem = str(e)
        if problem:
            log.warning("%s: %s; encoding it again", path, problem)
            todo.append(s)
    for stale in out.glob("*.tmp"):
        stale.unlink()
    bar = progress(todo) if progress is not None else todo
    for s in bar:
        lo, hi = s * shard_size, min(n, (s + 1) * shard_size)
        cols: dict[str, list] = {}
        for b0 in range(lo, hi, batch_size):
            b1 = min(hi, b0 + batch_size)
            items = [windows[i] for i in range(b0, b1)]
            for i, it in zip(range(b0, b1), items, strict=True):
                _check_window(i, it, ref, gripper)
            static = torch.stack([torch.as_tensor(it["rgb_static"]) for it in items])  # (N, F, H, W, 3) uint8
            cols.setdefault("latents", []).append(_check_latents(encode_frames(static), static, b0, b1, "latents"))
            if gripper:
                grip = torch.stack([torch.as_tensor(it["rgb_gripper"]) for it in items])  # (N, F, h, w, 3)
                z = _check_latents(encode_frames(grip), grip, b0, b1, "latents_gripper")
                cols.setdefault("latents_gripper", []).append(z)
            for k in ("lang_emb", "actions", "robot_obs"):
                if k in ref["keys"]:
                    cols.setdefault(k, []).append(
                        torch.stack([torch.as_tensor(it[k], dtype=torch.float32) for it in items])
                    )
            for k in ("frame", "episode"):
                if k in ref["keys"]:
                    try:
                        col = torch.tensor([int(it[k]) for it in items], dtype=torch.int64)
                    except (KeyError, TypeError, ValueError) as e:
                        raise ValueError(f"windows {b0}-{b1 - 1}: key {k!r} missing or not an integer ({e})") from e
                    cols.setdefault(k, []).append(col)
            for k in STRING_KEYS:
                cols.setdefault(k, []).extend(str(it.get(k, "")) for it in items)
        tensors = {k: torch.cat(v) for k, v in cols.items() if k not in STRING_KEYS}
        write_shard(out, s, tensors, {k: cols[k] for k in STRING_KEYS})
    meta["complete"] = True
    with _open_shard(out / shard_name(0)) as f:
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
