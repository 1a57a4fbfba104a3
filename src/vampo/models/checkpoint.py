"""Checked safetensors I/O in the diffusers directory layout (`config.json` + weights per sub-folder).

Loading never trusts a checkpoint silently: missing files, missing/unexpected keys, shape mismatches and
config mismatches raise a `ValueError`/`FileNotFoundError` that names the file and the keys at fault.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

log = logging.getLogger(__name__)

DIFFUSERS_WEIGHTS = "diffusion_pytorch_model.safetensors"
DIFFUSERS_INDEX = "diffusion_pytorch_model.safetensors.index.json"
MODULE_WEIGHTS = "model.safetensors"
CONFIG = "config.json"

_MAX_LISTED = 12


def _listed(keys: list[str]) -> str:
    keys = sorted(keys)
    more = f" … and {len(keys) - _MAX_LISTED} more" if len(keys) > _MAX_LISTED else ""
    return ", ".join(keys[:_MAX_LISTED]) + more


def read_json(path: Path) -> dict[str, Any]:
    """A JSON object from `path`; errors name the file."""
    if not path.is_file():
        raise FileNotFoundError(f"missing checkpoint file: {path}")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON: {e}") from e
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


META_FORMAT = 1  # the `format` of vampo_vpm.json / vampo_policy.json this code reads and writes


def read_meta_json(path: Path, section: str) -> Any:
    """`section` of a `vampo_*.json` file ({"format": 1, section: {...}}); errors name the file and key."""
    meta = read_json(path)
    missing = [k for k in ("format", section) if k not in meta]
    if missing:
        raise ValueError(f"{path}: missing key(s) {missing}")
    fmt = meta["format"]
    if fmt != META_FORMAT or isinstance(fmt, bool):
        raise ValueError(f"{path}: key 'format' must be {META_FORMAT} (the only version this code reads), got {fmt!r}")
    return meta[section]


def write_json(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")


def read_state_dict(folder: Path, weights_name: str = DIFFUSERS_WEIGHTS) -> dict[str, torch.Tensor]:
    """All tensors of a (possibly sharded) safetensors checkpoint in `folder`.

    For diffusers' default name the released alternatives are tried in turn, as `from_pretrained` does:
    `….safetensors`, `….fp16.safetensors` (sharded or not), then the pickled `….bin` / `….fp16.bin`, read with
    `torch.load(weights_only=True)` (tensors only: nothing in the file can run code).
    """
    names = [weights_name]
    if weights_name == DIFFUSERS_WEIGHTS:
        names.append(DIFFUSERS_WEIGHTS.replace(".safetensors", ".fp16.safetensors"))
    for name in names:
        state = _read_safetensors(folder, name)
        if state is not None:
            return state
    if weights_name == DIFFUSERS_WEIGHTS:
        for name in ("diffusion_pytorch_model.bin", "diffusion_pytorch_model.fp16.bin"):
            if (folder / name).is_file():
                return _read_bin(folder / name)
    single, index = folder / weights_name, folder / (weights_name + ".index.json")
    also = f" (nor {', '.join(names[1:])}, nor a .bin)" if len(names) > 1 else ""
    raise FileNotFoundError(f"missing checkpoint weights: {single} (nor a sharded {index.name}){also}")


def _read_safetensors(folder: Path, weights_name: str) -> dict[str, torch.Tensor] | None:
    single = folder / weights_name
    index = folder / (weights_name + ".index.json")
    if single.is_file():
        try:
            return load_file(str(single))
        except Exception as e:  # safetensors raises its own error types for torn/invalid files
            raise ValueError(f"{single}: not a readable safetensors file: {e}") from e
    if index.is_file():
        weight_map = read_json(index).get("weight_map")
        if not isinstance(weight_map, dict):
            raise ValueError(f"{index}: no 'weight_map' object")
        bad = sorted({repr(v) for v in weight_map.values() if not isinstance(v, str)})
        if bad:
            raise ValueError(f"{index}: 'weight_map' values must be shard file names, got {', '.join(bad)}")
        state: dict[str, torch.Tensor] = {}
        for shard in sorted(set(weight_map.values())):
            shard_path = folder / shard
            if not shard_path.is_file():
                raise FileNotFoundError(f"missing checkpoint shard {shard_path} (listed in {index})")
            try:
                state.update(load_file(str(shard_path)))
            except Exception as e:  # safetensors raises its own error types for torn/invalid files
                raise ValueError(f"{shard_path}: not a readable safetensors file: {e}") from e
        return state
    return None


def _read_bin(path: Path) -> dict[str, torch.Tensor]:
    try:
        state = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # a torn zip, or a pickle that holds more than tensors
        raise ValueError(f"{path}: not a readable tensor checkpoint ({type(e).__name__}: {str(e)[:200]})") from e
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path}: expected a mapping of parameter names to tensors")
    return state


def check_state_dict(module: nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """Raise naming every missing, unexpected or shape-mismatched key of `state` against `module`."""
    expected = module.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    mismatched = [
        f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and tuple(state[k].shape) != tuple(v.shape)
    ]
    problems = []
    if missing:
        problems.append(f"missing keys: {_listed(missing)}")
    if unexpected:
        problems.append(f"unexpected keys: {_listed(unexpected)}")
    if mismatched:
        problems.append(f"shape mismatches: {_listed(mismatched)}")
    if problems:
        raise ValueError(f"{source}: checkpoint does not match the model ({'; '.join(problems)})")


def load_checked(module: nn.Module, state: dict[str, torch.Tensor], source: str, assign: bool = False) -> nn.Module:
    """Check then load `state` into `module` (strict); dtypes are cast to the module's.

    `assign=True` makes the state's tensors the module's parameters (no copy): for a module built on the meta
    device, so a 1.5 B-parameter UNet exists once in host memory and is never randomly initialised.
    """
    check_state_dict(module, state, source)
    if not assign:
        module.load_state_dict(state, strict=True, assign=False)
        return module
    current = module.state_dict(keep_vars=True)
    state = {k: v.to(current[k].dtype) for k, v in state.items()}
    module.load_state_dict(state, strict=True, assign=True)
    left = [n for n, t in [*module.named_parameters(), *module.named_buffers()] if t.is_meta]
    if left:
        raise ValueError(f"{source}: no weights for {', '.join(left[:8])} (not in the checkpoint, not persistent)")
    return module


def save_module(folder: Path, module: nn.Module, config: dict[str, Any]) -> None:
    """`folder/config.json` + `folder/model.safetensors` (contiguous, shared tensors de-duplicated)."""
    folder.mkdir(parents=True, exist_ok=True)
    write_json(folder / CONFIG, config)
    state = {k: v.detach().contiguous().clone() for k, v in module.state_dict().items()}
    save_file(state, str(folder / MODULE_WEIGHTS))


def check_config_json(found: dict[str, Any], expected: dict[str, Any], source: str) -> None:
    """Raise naming every key whose value in a stored config differs from the expected one."""
    bad = []
    for k, v in expected.items():
        if k not in found:
            bad.append(f"{k}: missing (expected {v!r})")
        elif _norm(found[k]) != _norm(v):
            bad.append(f"{k}: expected {v!r}, found {found[k]!r}")
    if bad:
        raise ValueError(f"{source}: config mismatch ({'; '.join(bad)})")


def _norm(v: Any) -> Any:
    if isinstance(v, tuple | list):
        return [_norm(x) for x in v]
    if isinstance(v, float):
        return round(v, 9)
    return v
