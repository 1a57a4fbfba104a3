"""Reading VPP's policy checkpoint (`torch.save({"model": state_dict, "args": cfg})`) without running its code.

A real `last.pt` pickles VPP's hydra `DictConfig` under `args`. `torch.load(weights_only=True)` refuses any class it
does not know; we admit OmegaConf's container and node classes, `typing.Any`, `collections.defaultdict` and plain
types — but as inert stand-ins defined here, not OmegaConf itself: unpickling only fills their `__dict__`, so no
code from the file (or from OmegaConf) runs, and OmegaConf need not be installed. `args` comes back as plain
dicts, lists and scalars (interpolations stay as their `${…}` strings). docs/design.md §13.
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch
from torch import Tensor


class _Inert:
    """A pickled object's state, kept as data (`BUILD` fills `__dict__`; there is no `__setstate__`)."""


class _DictConfig(_Inert):
    pass


class _ListConfig(_Inert):
    pass


class _Metadata(_Inert):
    pass


class _Node(_Inert):  # AnyNode, StringNode, IntegerNode, …: the value is `_val`
    pass


class _AnyType:
    """Stands for `typing.Any` in OmegaConf metadata."""


class _DefaultDict(dict):
    """`collections.defaultdict(factory)` as an empty dict: the factory (a type reference) is never called."""

    def __init__(self, factory: Any = None):
        super().__init__()


_NODES = ("AnyNode", "StringNode", "IntegerNode", "FloatNode", "BooleanNode", "BytesNode", "PathNode")
_SAFE_GLOBALS: list[Any] = [
    (_DictConfig, "omegaconf.dictconfig.DictConfig"),
    (_ListConfig, "omegaconf.listconfig.ListConfig"),
    (_Metadata, "omegaconf.base.ContainerMetadata"),
    (_Metadata, "omegaconf.base.Metadata"),
    *[(_Node, f"omegaconf.nodes.{n}") for n in _NODES],
    (_AnyType, "typing.Any"),
    (_DefaultDict, "collections.defaultdict"),
    # Type references in OmegaConf metadata (`object_type=dict`, `element_type=int`, …); calling them builds plain
    # values only.
    dict,
    list,
    tuple,
    int,
    float,
    str,
    bool,
]


def plain(obj: Any) -> Any:
    """The stand-in tree of an unpickled DictConfig as plain dicts, lists and scalars."""
    if isinstance(obj, _DictConfig):
        content = obj.__dict__.get("_content")
        return {str(k): plain(v) for k, v in content.items()} if isinstance(content, dict) else content
    if isinstance(obj, _ListConfig):
        content = obj.__dict__.get("_content")
        return [plain(v) for v in content] if isinstance(content, list) else content
    if isinstance(obj, _Node):
        return plain(obj.__dict__.get("_val"))
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [plain(v) for v in obj]
    if isinstance(obj, str | int | float | bool) or obj is None:
        return obj
    return repr(obj)


def load_vpp_checkpoint(path: str | Path) -> tuple[dict[str, Tensor], dict[str, Any] | None]:
    """(state dict, `args` as plain data or None) of a VPP policy `.pt`; errors name the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"VPP policy checkpoint not found: {path}")
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{path}: not a torch.save zip archive (truncated, or not a VPP .pt checkpoint)")
    try:
        with torch.serialization.safe_globals(_SAFE_GLOBALS):
            obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        # torch's message names the refused global; nothing from the file was executed.
        lines = [ln for ln in str(e).splitlines() if "GLOBAL" in ln or "global" in ln] or [str(e)]
        why = lines[0].split("WeightsUnpickler error:")[-1].strip()[:300]
        raise ValueError(f"{path}: refused to unpickle (only tensors, plain values and OmegaConf containers are "
                         f"read; nothing was executed): {why}") from e  # fmt: skip
    except (RuntimeError, EOFError, OSError, zipfile.BadZipFile) as e:
        raise ValueError(f"{path}: not a readable torch checkpoint ({type(e).__name__}: {str(e)[:300]})") from e
    if not isinstance(obj, dict) or "model" not in obj:
        keys = sorted(obj) if isinstance(obj, dict) else type(obj).__name__
        raise ValueError(f"{path}: expected VPP's {{'model': state_dict, 'args': cfg}}, found {keys}")
    state = obj["model"]
    if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
        raise ValueError(f"{path}: 'model' must map parameter names to tensors")
    args = plain(obj["args"]) if "args" in obj else None
    return dict(state), args if isinstance(args, dict) else None
