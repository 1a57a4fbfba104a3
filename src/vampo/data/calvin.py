"""The CALVIN on-disk layout (DESIGN.md §5): writer, lazy reader and `CalvinWindows`.

A split folder holds one `episode_XXXXXXX.npz` per frame (7-digit global frame id) with the keys of
`FRAME_SPEC`, `ep_start_end_ids.npy` ((E, 2) inclusive frame ranges), and
`lang_annotations/auto_lang_ann.npy`, a pickled dict {"language": {"ann", "task", "emb" (N, 1, D)},
"info": {"episodes", "indx" [(start, end), ...]}}. Real CALVIN splits and ours are read by the same code.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

log = logging.getLogger(__name__)

# key -> (dtype kind, trailing shape; None = image size of the split)
FRAME_SPEC: dict[str, tuple[str, tuple[int, ...] | None]] = {
    "rgb_static": ("u", None),
    "rgb_gripper": ("u", None),
    "depth_static": ("f", None),
    "depth_gripper": ("f", None),
    "actions": ("f", (7,)),
    "rel_actions": ("f", (7,)),
    "robot_obs": ("f", (15,)),
    "scene_obs": ("f", (24,)),
}
EP_IDS = "ep_start_end_ids.npy"
LANG_DIR = "lang_annotations"
LANG_FILE = "auto_lang_ann.npy"


def frame_path(split_dir: str | Path, frame: int) -> Path:
    return Path(split_dir) / f"episode_{int(frame):07d}.npz"


def load_frame(split_dir: str | Path, frame: int, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """The arrays of one frame (all keys, or only `keys`)."""
    path = frame_path(split_dir, frame)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: frame {frame} is missing")
    with np.load(path) as z:
        want = list(z.files) if keys is None else list(keys)
        missing = [k for k in want if k not in z.files]
        if missing:
            raise KeyError(f"{path}: missing key(s) {missing}")
        return {k: z[k] for k in want}


def load_episodes(split_dir: str | Path) -> np.ndarray:
    path = Path(split_dir) / EP_IDS
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: {split_dir} is not a CALVIN split folder")
    return np.asarray(np.load(path), dtype=np.int64).reshape(-1, 2)


def load_annotations(split_dir: str | Path) -> dict[str, Any]:
    """{"ann": list[str], "task": list[str], "emb": (N, D) float32, "indx": (N, 2) int64}."""
    path = Path(split_dir) / LANG_DIR / LANG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found (language annotations of {split_dir})")
    try:
        d = np.load(path, allow_pickle=True).item()
        lang, info = d["language"], d["info"]
        ann, task, emb, indx = list(lang["ann"]), list(lang["task"]), np.asarray(lang["emb"]), info["indx"]
    except (KeyError, TypeError, ValueError, AttributeError, OSError) as e:
        raise ValueError(f"{path}: not a CALVIN annotation dict with language.ann/task/emb and info.indx ({e})") from e
    indx = np.asarray(indx, dtype=np.int64).reshape(-1, 2)
    return {"ann": ann, "task": task, "emb": emb.reshape(emb.shape[0], -1).astype(np.float32), "indx": indx}


class CalvinWriter:
    """Writes episodes frame by frame into a split folder; `flush` writes the episode and annotation indices.

    Annotations are (start, end, text, task) in global frame ids; `flush(encoder)` embeds their texts.
    """

    def __init__(self, split_dir: str | Path, compress: bool = True):
        self.dir = Path(split_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.compress = compress
        self.episodes: list[tuple[int, int]] = []
        self.annotations: list[tuple[int, int, str, str]] = []
        self.scenes: list[str] = []
        self.next_frame = 0

    @classmethod
    def resume(cls, split_dir: str | Path, compress: bool = True) -> CalvinWriter:
        """Continue a split written (and flushed) earlier: frames after the last flushed episode are rewritten."""
        w = cls(split_dir, compress)
        meta = w.dir / "generation_state.json"
        if meta.is_file():
            st = json.loads(meta.read_text())
            w.episodes = [tuple(e) for e in st["episodes"]]
            w.annotations = [tuple(a) for a in st["annotations"]]
            w.scenes = list(st["scenes"])
            w.next_frame = int(st["next_frame"])
        return w

    def write_frame(self, frame: int, arrays: dict[str, np.ndarray]) -> None:
        missing = [k for k in FRAME_SPEC if k not in arrays]
        if missing:
            raise ValueError(f"frame {frame}: missing key(s) {missing}")
        save = np.savez_compressed if self.compress else np.savez
        path = frame_path(self.dir, frame)
        tmp = path.with_name(path.stem + ".tmp.npz")
        save(tmp, **arrays)
        tmp.replace(path)

    def add_episode(
        self, frames: dict[str, np.ndarray], annotations: Sequence[tuple[int, int, str, str]], scene: str = ""
    ) -> tuple[int, int]:
        """Write T frames (`frames[key]` is (T, ...)); annotation ranges are local frame indices (inclusive)."""
        t = len(frames["rel_actions"])
        start = self.next_frame
        for i in range(t):
            self.write_frame(start + i, {k: frames[k][i] for k in FRAME_SPEC})
        end = start + t - 1
        for a, b, text, task in annotations:
            if not 0 <= a <= b < t:
                raise ValueError(f"annotation ({a}, {b}) {task!r} outside the episode of {t} frames")
            self.annotations.append((start + a, start + b, text, task))
        self.episodes.append((start, end))
        self.scenes.append(scene)
        self.next_frame = end + 1
        return start, end

    def flush(self, encoder) -> None:
        """Write ep_start_end_ids.npy, ep_lens.npy, scene_info.npy and the annotation dict (atomically)."""
        ids = np.asarray(self.episodes, dtype=np.int64).reshape(-1, 2)
        _save_npy(self.dir / EP_IDS, ids)
        _save_npy(self.dir / "ep_lens.npy", ids[:, 1] - ids[:, 0] + 1)
        scene_info = {}
        for (a, b), s in zip(self.episodes, self.scenes, strict=True):
            key = f"calvin_scene_{s}" if s else "scene"
            lo, hi = scene_info.get(key, (a, b))
            scene_info[key] = [min(lo, a), max(hi, b)]
        _save_npy(self.dir / "scene_info.npy", np.array(scene_info, dtype=object), allow_pickle=True)
        texts = [a[2] for a in self.annotations]
        emb = encoder.encode(texts) if texts else np.zeros((0, encoder.dim), np.float32)
        lang = {
            "language": {
                "ann": texts,
                "task": [a[3] for a in self.annotations],
                "emb": emb[:, None, :].astype(np.float32),
            },
            "info": {"episodes": [], "indx": [(int(a[0]), int(a[1])) for a in self.annotations]},
        }
        (self.dir / LANG_DIR).mkdir(exist_ok=True)
        _save_npy(self.dir / LANG_DIR / LANG_FILE, np.array(lang, dtype=object), allow_pickle=True)
        state = {
            "episodes": self.episodes,
            "annotations": self.annotations,
            "scenes": self.scenes,
            "next_frame": self.next_frame,
        }
        tmp = self.dir / "generation_state.json.tmp"
        tmp.write_text(json.dumps(state))
        tmp.replace(self.dir / "generation_state.json")


def _save_npy(path: Path, arr: np.ndarray, allow_pickle: bool = False) -> None:
    tmp = path.with_name(path.stem + ".tmp.npy")
    np.save(tmp, arr, allow_pickle=allow_pickle)
    tmp.replace(path)


class CalvinWindows(Dataset):
    """Frame windows of a CALVIN split (docs/interfaces.md); frames are read lazily per item.

    Window at t: frames t, t+s, …, t+(F−1)s and actions of t … t+K−1, all inside one language annotation
    (`annotated_only=True`) or one episode (`annotated_only=False`, with empty language).
    `pad_end=True` starts a window at every frame of the segment instead: indices past its last frame e read
    frame e (the scene held still, as CALVIN's loader pads observations) and the chunk repeats e's action (as
    `benchmarks/imitation_ceiling.py`'s state windows; CALVIN's loader pads relative motion with zeros instead).
    Without it the last (F−1)·s frames of a segment start no window, so an action head never sees the end of a
    subtask (tiny preset, F = 8, s = 4: 52 % of the tabletop's annotated frames, the success steps included).
    """

    def __init__(self, split_dir: str | Path, num_frames: int = 2, frame_stride: int = 1, action_chunk: int = 10,
                 annotated_only: bool = True, pad_end: bool = False):  # fmt: skip
        if num_frames < 1 or frame_stride < 1 or action_chunk < 1:
            raise ValueError(
                f"num_frames, frame_stride, action_chunk must be >= 1, got {num_frames}, {frame_stride}, {action_chunk}"
            )
        self.dir = Path(split_dir)
        self.F, self.s, self.K = num_frames, frame_stride, action_chunk
        self.episodes = load_episodes(self.dir)
        span = 0 if pad_end else max((num_frames - 1) * frame_stride, action_chunk - 1)
        starts, segs = [], []
        if annotated_only:
            self.lang = load_annotations(self.dir)
            ranges = self.lang["indx"]
        else:
            self.lang = None
            ranges = self.episodes
        ends = []
        for i, (a, b) in enumerate(ranges):
            n = b - span - a + 1
            if n > 0:
                starts.append(np.arange(a, a + n))
                segs.append(np.full(n, i))
            ends.append(b)
        self.t = np.concatenate(starts) if starts else np.zeros(0, np.int64)
        self.seg = np.concatenate(segs) if segs else np.zeros(0, np.int64)
        self.seg_end = np.asarray(ends, np.int64)  # last frame of each segment
        self.emb_dim = self.lang["emb"].shape[1] if self.lang is not None else 0

    def __len__(self) -> int:
        return len(self.t)

    def __getitem__(self, i: int) -> dict[str, Any]:
        t, seg = int(self.t[i]), int(self.seg[i])
        last = int(self.seg_end[seg])  # without pad_end no index reaches past it
        frame_ids = [min(t + j * self.s, last) for j in range(self.F)]
        action_ids = [min(t + k, last) for k in range(self.K)]
        cache: dict[int, dict[str, np.ndarray]] = {}
        for f in sorted(set(frame_ids) | set(action_ids)):
            keys = (["rgb_static", "rgb_gripper"] if f in frame_ids else []) + (
                ["rel_actions"] if f in action_ids else []
            )
            if f == t:
                keys.append("robot_obs")
            cache[f] = load_frame(self.dir, f, keys)
        episode = int(np.searchsorted(self.episodes[:, 1], t))
        item = {
            "rgb_static": torch.from_numpy(np.stack([cache[f]["rgb_static"] for f in frame_ids])),  # (F, H, W, 3)
            "rgb_gripper": torch.from_numpy(np.stack([cache[f]["rgb_gripper"] for f in frame_ids])),  # (F, h, w, 3)
            "actions": torch.from_numpy(
                np.stack([cache[f]["rel_actions"] for f in action_ids]).astype(np.float32)
            ),  # (K, 7)
            "robot_obs": torch.from_numpy(cache[t]["robot_obs"].astype(np.float32)),  # (15,)
            "frame": t,
            "episode": episode,
        }
        if self.lang is not None:
            item["lang_emb"] = torch.from_numpy(self.lang["emb"][seg])  # (D,)
            item["lang"], item["task"] = self.lang["ann"][seg], self.lang["task"][seg]
        else:
            item["lang_emb"] = torch.zeros(0)
            item["lang"], item["task"] = "", ""
        return item
