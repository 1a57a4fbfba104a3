"""`check_split`: validate a CALVIN-layout split folder file by file; errors name the file and the problem."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from vampo.data.calvin import (
    EP_IDS,
    FRAME_SPEC,
    LANG_DIR,
    LANG_FILE,
    check_frame_array,
    frame_path,
    load_annotations,
    read_npz,
)


class DataCheckError(ValueError):
    """The split is malformed; the message names the file and the problem."""


def _frame(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise DataCheckError(f"{path}: missing frame file")
    try:
        return read_npz(path)
    except ValueError as e:
        raise DataCheckError(str(e)) from e


def _check_frame(path: Path, arrs: dict[str, np.ndarray], sizes: dict[str, tuple[int, ...]]) -> None:
    for key, (_, shape) in FRAME_SPEC.items():
        if key not in arrs:
            raise DataCheckError(f"{path}: missing key {key!r} (has {sorted(arrs)})")
        a = arrs[key]
        try:
            check_frame_array(path, key, a)
        except ValueError as e:
            raise DataCheckError(str(e)) from e
        if shape is None:  # one image size per camera and split
            cam = key.split("_")[1]
            hw = tuple(a.shape[:2])
            if cam in sizes and sizes[cam] != hw:
                raise DataCheckError(
                    f"{path}: key {key!r} has size {hw}, but the {cam} camera is {sizes[cam]} elsewhere in the split"
                )
            sizes.setdefault(cam, hw)
    rel = arrs["rel_actions"]
    if np.abs(rel).max() > 1.0 + 1e-6:
        raise DataCheckError(f"{path}: rel_actions outside [-1, 1]: {rel.tolist()}")


def check_split(path: str | Path, every: int = 1) -> dict[str, Any]:
    """Validate a split folder (the one holding ep_start_end_ids.npy); return a summary dict.

    Every frame file of every episode is opened (or every `every`-th one plus each episode's first and last).
    Raises `DataCheckError` (a ValueError) or FileNotFoundError naming the file and the problem.
    """
    split = Path(path)
    if not split.is_dir():
        raise FileNotFoundError(f"{split}: not a folder")
    ep_path = split / EP_IDS
    if not ep_path.is_file():
        raise FileNotFoundError(f"{ep_path}: missing (PATH must be a split folder holding {EP_IDS})")
    try:
        eps = np.load(ep_path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise DataCheckError(f"{ep_path}: unreadable ({e})") from e
    if eps.ndim != 2 or eps.shape[1] != 2 or eps.dtype.kind not in "iu":
        raise DataCheckError(f"{ep_path}: expected an integer array of shape (E, 2), got {eps.dtype} {eps.shape}")
    if len(eps) == 0:
        raise DataCheckError(f"{ep_path}: no episodes")
    order = np.argsort(eps[:, 0])
    for i in range(len(eps)):
        a, b = eps[i]
        if a > b:
            raise DataCheckError(f"{ep_path}: episode {i} has start {a} > end {b}")
    s = eps[order]
    overlap = np.flatnonzero(s[1:, 0] <= s[:-1, 1])
    if len(overlap):
        j = overlap[0]
        raise DataCheckError(f"{ep_path}: episodes {s[j].tolist()} and {s[j + 1].tolist()} overlap")
    sizes: dict[str, tuple[int, ...]] = {}
    layout: dict[str, list] | None = None  # every key of the first frame: [shape, dtype]; the others must match
    frames = 0
    for a, b in eps:
        ids = range(int(a), int(b) + 1)
        if every > 1:
            ids = sorted(set(range(int(a), int(b) + 1, every)) | {int(a), int(b)})
        for f in ids:
            p = frame_path(split, f)
            arrs = _frame(p)
            _check_frame(p, arrs, sizes)
            keys = {k: [list(v.shape), str(v.dtype)] for k, v in sorted(arrs.items())}
            if layout is None:
                layout = keys
            elif keys != layout:
                diff = sorted(k for k in set(keys) | set(layout) if keys.get(k) != layout.get(k))
                raise DataCheckError(f"{p}: keys {diff} differ from the split's first frame ({layout})")
        frames += int(b - a + 1)
    lang_path = split / LANG_DIR / LANG_FILE
    if not lang_path.is_file():
        raise FileNotFoundError(f"{lang_path}: missing language annotations")
    try:
        lang = load_annotations(split)  # checks the dict's keys, shapes and lengths; never unpickles code
    except ValueError as e:
        raise DataCheckError(str(e)) from e
    n = len(lang["ann"])
    for i, (a, b) in enumerate(lang["indx"]):
        inside = (s[:, 0] <= a) & (b <= s[:, 1]) & (a <= b)
        if not inside.any():
            raise DataCheckError(
                f"{lang_path}: annotation {i} ({lang['task'][i]!r}) covers frames [{a}, {b}], outside every episode"
            )
        if not all(isinstance(t, str) for t in (lang["ann"][i], lang["task"][i])):
            raise DataCheckError(f"{lang_path}: annotation {i} has a non-string ann or task")
    counts = Counter(lang["task"])
    return {
        "path": str(split),
        "episodes": int(len(eps)),
        "frames": frames,
        "annotations": n,
        "tasks": len(counts),
        "task_counts": dict(sorted(counts.items())),
        "frame_ids": [int(s[0, 0]), int(s[-1, 1])],
        "rgb_static": [*sizes.get("static", ()), 3],
        "rgb_gripper": [*sizes.get("gripper", ()), 3],
        "emb_dim": int(lang["emb"].shape[1]) if n else 0,
        "frame_keys": layout,
    }
