"""Strict typed configuration, independent of any section: build config dataclasses from nested
mappings (unknown keys, wrong types and invalid values are :class:`~aqf.errors.ConfigError` naming the
dotted key), dotted ``key=value`` overrides, plain dicts and YAML back. :mod:`aqf.config` composes
the sections into ``AQFConfig`` and loads presets with these; packages that only convert or compare
configs import this module, not the whole config."""

from __future__ import annotations

import copy
import dataclasses
import difflib
import types
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import yaml

from aqf.errors import ConfigError
from aqf.run_folder import config_differences


def _get_attr_path(obj: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


def _set_attr_path(obj: Any, dotted: str, value: Any) -> None:
    *parents, last = dotted.split(".")
    for part in parents:
        obj = getattr(obj, part)
    setattr(obj, last, value)


def _pop_dotted(tree: dict, dotted: str) -> Any:
    """``(tree without dotted, its value)``; the value is None (and the tree the same object) when
    absent. The caller's tree is not changed (the popped tree is a copy)."""
    *parents, last = dotted.split(".")
    node = tree
    for part in parents:
        if not isinstance(node, dict) or not isinstance(node.get(part), dict):
            return tree, None
        node = node[part]
    if last not in node:
        return tree, None
    tree = copy.deepcopy(tree)
    node = tree
    for part in parents:
        node = node[part]
    return tree, node.pop(last)


def parse_override(text: str) -> tuple[str, Any]:
    """Parses ``a.b.c=value``; the value is read as YAML (so 3, 0.5, true, [1, 2] keep their types)."""
    if "=" not in text:
        raise ConfigError(f"override '{text}' must look like key.path=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"override '{text}' has an empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    return key, value


def _set_dotted(tree: dict, key: str, value: Any) -> None:
    parts = key.split(".")
    node = tree
    for i, part in enumerate(parts[:-1]):
        nxt = node.get(part)
        if nxt is None:
            nxt = node[part] = {}
        elif not isinstance(nxt, dict):
            raise ConfigError(f"config key '{'.'.join(parts[: i + 1])}' is not a section")
        node = nxt
    node[parts[-1]] = value


def apply_overrides(tree: dict, overrides: list[str] | None) -> dict:
    """Applies dotted ``key=value`` overrides to a nested config mapping (in place; returned)."""
    for item in overrides or []:
        key, value = parse_override(item)
        _set_dotted(tree, key, value)
    return tree


def from_dict(cls: type, data: Any, prefix: str = "") -> Any:
    """Builds dataclass ``cls`` from a nested mapping with strict key and type checks. A root class
    with a ``DERIVED_KEYS`` mapping (``derived -> source``, e.g. AQFConfig's) may find those keys in
    the tree; each must equal the value it follows, which the class itself derives."""
    where = prefix or "<root>"
    if not isinstance(data, dict):
        raise ConfigError(f"config key '{where}' must be a mapping, got {type(data).__name__}")
    derived_keys = getattr(cls, "DERIVED_KEYS", None) if not prefix else None
    if derived_keys:
        given = {}
        for derived in derived_keys:
            data, value = _pop_dotted(data, derived)
            if value is not None:
                given[derived] = value
        cfg = _build(cls, data, "")
        for derived, value in given.items():
            source = derived_keys[derived]
            if value != _get_attr_path(cfg, derived):
                raise ConfigError(
                    f"{derived} = {value!r} differs from {source} = {_get_attr_path(cfg, source)!r}; "
                    f"{derived} follows {source}: set that one"
                )
        return cfg
    return _build(cls, data, prefix)


def _build(cls: type, data: dict, prefix: str) -> Any:
    """:func:`from_dict` without the derived-key handling (for every level below the root)."""
    where = prefix or "<root>"
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    kwargs = {}
    for key, value in data.items():
        dotted = f"{prefix}.{key}" if prefix else str(key)
        if key not in fields:
            hint = difflib.get_close_matches(str(key), list(fields), n=1)
            extra = f"; did you mean '{hint[0]}'?" if hint else ""
            raise ConfigError(f"unknown config key '{dotted}'{extra}")
        kwargs[key] = _coerce(hints[key], value, dotted)
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(tp: Any, value: Any, key: str) -> Any:
    origin = get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"config key '{key}' must be a mapping, got {type(value).__name__}")
        return _build(tp, value, key)
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(arg, value, key)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"config key '{key}' expects {_type_name(tp)}, got {value!r}")
    if origin is Literal:
        allowed = get_args(tp)
        if value not in allowed:
            raise ConfigError(f"config key '{key}' must be one of {list(allowed)}, got {value!r}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key '{key}' expects a list, got {type(value).__name__} {value!r}")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"config key '{key}' expects {len(args)} values, got {len(value)}")
            return tuple(_coerce(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
        item_tp = args[0] if args else Any
        items = [_coerce(item_tp, v, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"config key '{key}' expects a mapping, got {type(value).__name__}")
        _, vt = get_args(tp) or (str, Any)
        return {str(k): _coerce(vt, v, f"{key}.{k}") for k, v in value.items()}
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"config key '{key}' expects bool, got {type(value).__name__} {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"config key '{key}' expects int, got {type(value).__name__} {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # YAML 1.1 reads "1e-3" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(f"config key '{key}' expects float, got {type(value).__name__} {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"config key '{key}' expects str, got {type(value).__name__} {value!r}")
    raise ConfigError(f"config key '{key}' has unsupported type {_type_name(tp)}")


# Settings that change how fast a run goes, not what it computes (the same results to float
# rounding): a training run or a study folder may be resumed with any of them changed.
SPEED_ONLY_KEYS = (
    "train.policy.encode_cache_mb",
    "train.policy.compile",
    "train.policy.compile_parts",
    "train.policy.loader_workers",
    "backbone.vision_runner",
    "train.backbone.frozen_tower_cache_mb",
)


# settings that only describe a run (the preset's notes, printed in its report)
DESCRIPTION_ONLY_KEYS = ("reproduce.notes",)


def result_differences(old: dict | None, new: dict | None, defaults: dict, prefix: str = "config") -> list[str]:
    """:func:`config_differences` of two config trees (under ``prefix``) that change a result: a
    field added since ``old`` was recorded, at its schema default (``defaults``: the tree of
    ``AQFConfig()``), and the :data:`SPEED_ONLY_KEYS` and :data:`DESCRIPTION_ONLY_KEYS` are left out."""
    speed_only = tuple(f"{prefix}.{k}:" for k in SPEED_ONLY_KEYS + DESCRIPTION_ONLY_KEYS)
    return [d for d in config_differences(old, new, prefix, defaults) if not d.startswith(speed_only)]


def to_dict(cfg: Any) -> dict:
    """Plain nested dict of a config dataclass (for YAML dumps and run records)."""
    return dataclasses.asdict(cfg)


def dump_yaml(cfg: Any) -> str:
    def plain(x: Any) -> Any:
        if isinstance(x, dict):
            return {k: plain(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [plain(v) for v in x]
        return x

    return yaml.safe_dump(plain(to_dict(cfg)), sort_keys=False)


__all__ = [
    "SPEED_ONLY_KEYS",
    "DESCRIPTION_ONLY_KEYS",
    "apply_overrides",
    "config_differences",
    "dump_yaml",
    "from_dict",
    "parse_override",
    "result_differences",
    "to_dict",
]
