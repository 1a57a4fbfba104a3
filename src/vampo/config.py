"""Typed run configs: dataclasses, YAML presets under `vampo/configs/`, and `key=value` overrides.

A stage defines a (possibly nested) dataclass; `load_config` starts from its defaults, applies a preset
(a name such as `smoke` or a path to a YAML file), then `a.b=value` overrides, checking every key and type.
`save_config` writes the resolved config into the run folder so that a run can be reproduced or resumed.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

T = TypeVar("T")

CONFIG_DIR = Path(__file__).parent / "configs"


class ConfigError(ValueError):
    """A config file, key or value is wrong; the message names which."""


def preset_path(preset: str, stage: str | None = None) -> Path:
    """Resolve a preset name (`smoke`, or `<stage>_smoke` when present) or a YAML path to a file."""
    p = Path(preset)
    if p.suffix in (".yaml", ".yml"):
        if not p.is_file():
            raise ConfigError(f"config file not found: {p}")
        return p
    candidates = ([CONFIG_DIR / f"{stage}_{preset}.yaml"] if stage else []) + [CONFIG_DIR / f"{preset}.yaml"]
    for c in candidates:
        if c.is_file():
            return c
    known = sorted(f.stem for f in CONFIG_DIR.glob("*.yaml"))
    raise ConfigError(f"unknown preset {preset!r} (looked for {[str(c) for c in candidates]}; known: {known})")


def _check_type(value: Any, tp: Any, key: str, source: str) -> Any:
    """Coerce/validate `value` against the annotation `tp`; raise naming the key on mismatch."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _check_type(value, a, key, source)
            except ConfigError:
                continue
        raise ConfigError(f"{source}: key {key!r}: {value!r} matches none of {tp}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{source}: key {key!r}: {value!r} is not one of {list(args)}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{source}: key {key!r}: expected a list, got {value!r}")
        item_tp = args[0] if args else Any
        items = [_check_type(v, item_tp, f"{key}[{i}]", source) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: key {key!r}: expected a mapping, got {value!r}")
        return dict(value)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: key {key!r}: expected a mapping for {tp.__name__}, got {value!r}")
        return _from_dict(tp, value, source, prefix=f"{key}.")
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads "1e-6" (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{source}: key {key!r}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: key {key!r}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: key {key!r}: expected true/false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: key {key!r}: expected a string, got {value!r}")
        return value
    return value


def _from_dict(cls: type[T], data: dict[str, Any], source: str, prefix: str = "", base: T | None = None) -> T:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {[prefix + u for u in unknown]} for {cls.__name__}")
    cur = base if base is not None else cls()
    kwargs = {}
    for name, value in data.items():
        tp = hints[name]
        old = getattr(cur, name)
        if dataclasses.is_dataclass(tp) and isinstance(value, dict):
            kwargs[name] = _from_dict(tp, value, source, prefix=f"{prefix}{name}.", base=old)
        else:
            kwargs[name] = _check_type(value, tp, prefix + name, source)
    return dataclasses.replace(cur, **kwargs)


def parse_overrides(overrides: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """`["a.b=3", "c=[1,2]"]` → `{"a": {"b": 3}, "c": [1, 2]}`; values are parsed as YAML scalars."""
    out: dict[str, Any] = {}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form key=value")
        key, raw = item.split("=", 1)
        value = yaml.safe_load(raw) if raw != "" else ""
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r} conflicts with another override of {p!r}")
        node[parts[-1]] = value
    return out


def load_config(
    cls: type[T], preset: str | None = None, overrides: list[str] | tuple[str, ...] = (), stage: str | None = None
) -> T:
    """Defaults of `cls` ← preset YAML ← overrides; every key and type is checked."""
    cfg = cls()
    if preset is not None:
        path = preset_path(preset, stage)
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"{path}: not valid YAML: {e}") from e
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: top level must be a mapping, got {type(data).__name__}")
        cfg = _from_dict(cls, data, str(path), base=cfg)
    if overrides:
        cfg = _from_dict(cls, parse_overrides(overrides), "command-line override", base=cfg)
    return cfg


def apply_overrides(cfg: T, overrides: list[str] | tuple[str, ...], source: str) -> T:
    """`cfg` with `key=value` overrides applied (checked like the command line's); `source` names them in errors."""
    return _from_dict(type(cfg), parse_overrides(overrides), source, base=cfg) if overrides else cfg


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """A plain, YAML-safe dict of a dataclass config (tuples become lists)."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, list | tuple):
            return [conv(x) for x in v]
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        if isinstance(v, Path):
            return str(v)
        return v

    return conv(cfg)


def save_config(cfg: Any, path: str | Path) -> None:
    """Write the resolved config as YAML (the run folder's `config.yaml`)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(yaml.safe_dump(config_to_dict(cfg), sort_keys=False))


def config_from_file(cls: type[T], path: str | Path) -> T:
    """Load a resolved `config.yaml` written by `save_config` back into `cls`."""
    path = Path(path)
    data = yaml.safe_load(path.read_text()) or {}
    return _from_dict(cls, data, str(path))
