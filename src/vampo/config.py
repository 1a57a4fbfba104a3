"""Typed run configs: dataclasses, YAML presets under `vampo/configs/`, and `key=value` overrides.

A stage defines a (possibly nested) dataclass; `load_config` starts from its defaults, applies a preset
(a name such as `smoke` or a path to a YAML file), then `a.b=value` overrides, checking every key and type.
`save_config` writes the resolved config into the run folder so that a run can be reproduced or resumed.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml

T = TypeVar("T")
log = logging.getLogger(__name__)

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


def _type_name(tp: Any) -> str:
    """How an error message names what a field annotated `tp` takes."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Literal:
        return f"one of {list(args)}"
    if origin in (list, tuple):
        return f"a list ({_type_name(args[0])} each)" if args else "a list"
    if origin is dict:
        return "a mapping"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in args if a is not type(None)) + (" or null" if type(None) in args
                                                                                   else "")  # fmt: skip
    if dataclasses.is_dataclass(tp):
        return f"a mapping ({tp.__name__})"
    return {bool: "true/false", int: "an integer", float: "a number (finite)", str: "a string"}.get(tp, str(tp))


def _check_type(value: Any, tp: Any, key: str, source: str, strict: bool = False) -> Any:
    """`value` checked (and coerced where lossless) against the annotation `tp`; raise naming the key and value.

    `strict` (stored checkpoint configs) takes values only as JSON writes them: no "1e-6"-string numbers.
    """
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)

    def bad() -> ConfigError:
        return ConfigError(f"{source}: key {key!r} must be {_type_name(tp)}, got {value!r}")

    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _check_type(value, a, key, source, strict)
            except ConfigError:
                continue
        raise bad()
    if origin is typing.Literal:
        if not any(type(value) is type(a) and value == a for a in args):  # True is not 1 here
            raise bad()
        return value
    if origin in (list, tuple):
        if not isinstance(value, list | tuple):
            raise bad()
        item_tp = args[0] if args else Any
        try:
            items = [_check_type(v, item_tp, f"{key}[{i}]", source, strict) for i, v in enumerate(value)]
        except ConfigError:
            raise bad() from None
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise bad()
        return dict(value)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise bad()
        return _dataclass_value(tp, value, source, f"{key}.", None)
    if tp is float:
        if isinstance(value, str) and not strict:  # YAML 1.1 reads "1e-6" (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise bad()
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad()
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise bad()
        return value
    if tp is str:
        if not isinstance(value, str):
            raise bad()
        return value
    return value


def _from_dict(cls: type[T], data: dict[str, Any], source: str, prefix: str = "", base: T | None = None,
               complete: bool = False, optional: Mapping[type, frozenset[str]] | None = None) -> T:  # fmt: skip
    """A `cls` from `data` on top of `base` (default: the class defaults); every key and value is checked.

    `complete` (a stored checkpoint config): every field must be present, bar the class's `optional` ones (keys
    older checkpoints lack, which then mean their default, with a warning), and values are taken strictly.
    """
    if not isinstance(data, dict):
        where = f"key {prefix.rstrip('.')!r}" if prefix else "the config"
        raise ConfigError(f"{source}: {where} must be a mapping ({cls.__name__}), got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {[prefix + u for u in unknown]} for {cls.__name__}")
    if complete:
        legacy = (optional or {}).get(cls, frozenset())
        missing = [k for k in fields if k not in data and k not in legacy]
        if missing:
            raise ConfigError(f"{source}: missing key(s) {[prefix + k for k in missing]} of {cls.__name__} (every "
                              "key is required: a default filled in silently could describe another model than "
                              "the weights)")  # fmt: skip
        for k in sorted(legacy - set(data)):
            log.warning("%s: no key %r (an older checkpoint); using %r", source, prefix + k, fields[k].default)
    cur = base if base is not None else cls()
    kwargs = {}
    for name, value in data.items():
        tp = hints[name]
        if complete and dataclasses.is_dataclass(tp):
            kwargs[name] = _from_dict(tp, value, source, f"{prefix}{name}.", None, complete, optional)
        elif dataclasses.is_dataclass(tp) and isinstance(value, dict):
            kwargs[name] = _dataclass_value(tp, value, source, f"{prefix}{name}.", getattr(cur, name))
        else:
            kwargs[name] = _check_type(value, tp, prefix + name, source, strict=complete)
    return dataclasses.replace(cur, **kwargs)


def from_dict(cls: type[T], data: Any, source: str, *, complete: bool = False,
              optional: Mapping[type, frozenset[str]] | None = None, prefix: str = "") -> T:  # fmt: skip
    """The one typed loader: a `cls` from a (nested) mapping — a YAML preset, or with `complete` a checkpoint's
    stored config; errors (`ConfigError`) name `source`, the dotted key, what it must be and the value found."""
    return _from_dict(cls, data, source, prefix=prefix, complete=complete, optional=optional)


def config_diff(expected: Any, actual: Any, prefix: str = "") -> list[str]:
    """'key: expected …, found …' for the fields where two config dataclasses differ (floats to 1e-6)."""
    out = []
    for f in dataclasses.fields(expected):
        a, b = getattr(expected, f.name), getattr(actual, f.name)
        if dataclasses.is_dataclass(a):
            out += config_diff(a, b, f"{prefix}{f.name}.")
        elif isinstance(a, float) and isinstance(b, float):
            if not math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-12):
                out.append(f"{prefix}{f.name}: expected {a!r}, found {b!r}")
        elif a != b:
            out.append(f"{prefix}{f.name}: expected {a!r}, found {b!r}")
    return out


def _dataclass_value(tp: type, data: dict[str, Any], source: str, prefix: str, old: Any) -> Any:
    """A nested config from a mapping, on top of `old`, with two conveniences every stage shares:

    - `preset: NAME` in the mapping starts from that stage preset (the class says which stage, `PRESET_STAGE`);
    - a *choice* type (one with `choose(name) -> class`, e.g. an environment's settings) takes its class from the
      mapping's `name` key; switching class starts from the new class's defaults.
    """
    data = dict(data)
    if "preset" in data and "preset" not in {f.name for f in dataclasses.fields(tp)}:
        stage = getattr(tp, "PRESET_STAGE", None)
        if stage is None:
            raise ConfigError(f"{source}: key {prefix}preset: {tp.__name__} has no presets")
        old = load_config(tp, str(data.pop("preset")), stage=stage)
    choose = getattr(tp, "choose", None)
    if callable(choose):
        name = data.get("name", getattr(old, "name", None))
        try:
            cls = choose(name) if name is not None else tp
        except (KeyError, ValueError) as e:
            raise ConfigError(f"{source}: key {prefix}name: {e.args[0] if e.args else e}") from e
        if old is not None and type(old) is not cls:
            old = None  # another class: its own defaults (the old values were the other class's)
        tp = cls
    return _from_dict(tp, data, source, prefix=prefix, base=old)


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
    """Defaults of `cls` ← preset YAML ← overrides; every key and type is checked. A preset file may itself start
    from another preset of its stage (`preset: NAME` at its top level)."""
    cfg = cls()
    if preset is not None:
        path = preset_path(preset, stage)
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"{path}: not valid YAML: {e}") from e
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: top level must be a mapping, got {type(data).__name__}")
        cfg = _dataclass_value(cls, data, str(path), "", cfg)
    if overrides:
        cfg = _from_dict(cls, parse_overrides(overrides), "command-line override", base=cfg)
    return cfg


def apply_overrides(cfg: T, overrides: list[str] | tuple[str, ...], source: str) -> T:
    """`cfg` with `key=value` overrides applied (checked like the command line's); `source` names them in errors."""
    return _from_dict(type(cfg), parse_overrides(overrides), source, base=cfg) if overrides else cfg


def apply_values(cfg: T, data: dict[str, Any], source: str) -> T:
    """`cfg` with the (nested) values of `data` applied, checked like a YAML file's; `source` names them in errors."""
    return _from_dict(type(cfg), data, source, base=cfg) if data else cfg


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
