"""Typed configuration: dataclasses built from YAML presets plus dotted command-line overrides.

Each module owns the dataclass that configures it (``aqf.sim.configuration_sim`` for the simulator);
this file composes them into :class:`AQFConfig` and implements strict loading: an unknown key, a
wrong type or an invalid value is a :class:`ConfigError` that names the dotted key.

    cfg = load_config("tiny", ["sim.camera.width=128", "seed=3"])
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import importlib.resources
import os
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import yaml

from aqf.analysis.configuration_analysis import AnalysisConfig
from aqf.data.configuration_data import DataConfig
from aqf.errors import ConfigError
from aqf.eval.configuration_eval import EvalConfig
from aqf.model.configuration_backbone import BackboneConfig
from aqf.model.configuration_vla import PolicyConfig
from aqf.reproduce.configuration_reproduce import ReproduceConfig
from aqf.run_folder import config_differences  # noqa: F401 (re-exported)
from aqf.sim.configuration_sim import SimConfig
from aqf.train.configuration_train import TrainConfig


@dataclass
class AQFConfig:
    """Root config of a run. ``seed`` seeds every stochastic step that does not take its own seed."""

    seed: int = 0
    preset: str = "custom"
    sim: SimConfig = field(default_factory=SimConfig)
    data: DataConfig = field(default_factory=DataConfig)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    analysis: AnalysisConfig = field(default_factory=AnalysisConfig)
    reproduce: ReproduceConfig = field(default_factory=ReproduceConfig)

    def __post_init__(self) -> None:
        # numpy and torch seeds are unsigned 32-bit; a negative one fails deep inside a generator
        if not 0 <= self.seed <= 2**32 - 1:
            raise ConfigError(f"seed must be in 0..{2**32 - 1}, got {self.seed}")
        for derived, source in DERIVED_KEYS.items():
            _set_attr_path(self, derived, _get_attr_path(self, source))


# Keys whose value follows another one (derived -> source). Config trees may carry them (run records
# and checkpoints hold every field); a value that differs from its source is an error, not silently
# overridden.
DERIVED_KEYS = {"data.sampling.horizon": "policy.head.horizon"}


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


def config_dir() -> Path:
    """Directory holding the YAML presets: ``$AQF_CONFIG_DIR`` when set, else the presets shipped inside
    the package (``aqf/configs``, read with :mod:`importlib.resources`, so a wheel install finds them)."""
    env = os.environ.get("AQF_CONFIG_DIR")
    if env:
        return Path(env)
    return packaged_path("configs")


def packaged_path(name: str) -> Path:
    """A data file or folder shipped inside the ``aqf`` package, as a filesystem path.

    Raises :class:`ConfigError` when the package is installed somewhere that has no filesystem
    (e.g. a zip import), which this package does not support."""
    resource = importlib.resources.files("aqf").joinpath(name)
    if not isinstance(resource, Path):
        raise ConfigError(f"the aqf package is not installed on a filesystem ({resource!r}); reinstall it with pip")
    return resource


def list_presets() -> list[str]:
    d = config_dir()
    return sorted(p.stem for p in d.glob("*.yaml")) if d.is_dir() else []


class _UniqueKeyLoader(yaml.SafeLoader):
    """YAML's safe loader, refusing a key given twice in one mapping (YAML itself keeps the last)."""

    def construct_mapping(self, node, deep=False):
        seen = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None,
                    None,
                    f"key '{key}' appears twice (lines {seen[key] + 1} and {key_node.start_mark.line + 1})",
                    key_node.start_mark,
                )
            seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """A YAML error on one line: the problem and where."""
    problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
    mark = getattr(exc, "problem_mark", None)
    return f"{problem} (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else problem


def _read_yaml(path: Path) -> dict:
    try:
        data = yaml.load(path.read_text(encoding="utf-8"), Loader=_UniqueKeyLoader)
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file '{path}' is not valid YAML: {_yaml_problem(exc)}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file '{path}' is not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    except OSError as exc:
        raise ConfigError(f"config file '{path}' cannot be read: {exc.strerror}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file '{path}' must hold a mapping at the top level")
    return data


def resolve_preset(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml"):
        if not p.is_file():
            raise ConfigError(f"config file '{p}' does not exist")
        return p
    candidate = config_dir() / f"{name_or_path}.yaml"
    if candidate.is_file():
        return candidate
    names = list_presets()
    hint = difflib.get_close_matches(name_or_path, names, n=1)
    msg = f"unknown preset '{name_or_path}' (available: {', '.join(names) or 'none'})"
    if hint:
        msg += f"; did you mean '{hint[0]}'?"
    raise ConfigError(msg)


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


def merge_trees(base: dict, top: dict) -> dict:
    """``top`` over ``base``: mappings merge key by key, everything else (lists included) is replaced."""
    out = dict(base)
    for k, v in top.items():
        out[k] = merge_trees(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def read_preset_tree(path: Path, _chain: tuple[Path, ...] = ()) -> dict:
    """The mapping of a preset file with its ``extends: NAME`` chain resolved (base first)."""
    path = path.resolve()
    if path in _chain:
        raise ConfigError(
            f"config file '{path}' extends itself (chain: {' -> '.join(p.stem for p in _chain + (path,))})"
        )
    tree = _read_yaml(path)
    base = tree.pop("extends", None)
    if base is None:
        return tree
    if not isinstance(base, str):
        raise ConfigError(f"config file '{path}': 'extends' must name a preset, got {base!r}")
    return merge_trees(read_preset_tree(resolve_preset(base), _chain + (path,)), tree)


def load_config(preset: str = "tiny", overrides: list[str] | None = None) -> AQFConfig:
    """Loads a preset (a name shipped in ``aqf/configs/`` or a YAML path; ``extends: NAME`` inherits another
    preset) and applies dotted overrides."""
    path = resolve_preset(preset)
    tree = read_preset_tree(path)
    tree.setdefault("preset", path.stem)
    return from_dict(AQFConfig, apply_overrides(tree, overrides))


def apply_overrides(tree: dict, overrides: list[str] | None) -> dict:
    """Applies dotted ``key=value`` overrides to a nested config mapping (in place; returned)."""
    for item in overrides or []:
        key, value = parse_override(item)
        _set_dotted(tree, key, value)
    return tree


def from_dict(cls: type, data: Any, prefix: str = "") -> Any:
    """Builds dataclass ``cls`` from a nested mapping with strict key and type checks. A whole
    :class:`AQFConfig` tree may hold the derived keys (:data:`DERIVED_KEYS`); each must equal the
    value it follows."""
    where = prefix or "<root>"
    if not isinstance(data, dict):
        raise ConfigError(f"config key '{where}' must be a mapping, got {type(data).__name__}")
    if cls is AQFConfig and not prefix:
        given = {}
        for derived in DERIVED_KEYS:
            data, value = _pop_dotted(data, derived)
            if value is not None:
                given[derived] = value
        cfg = _build(cls, data, "")
        for derived, value in given.items():
            source = DERIVED_KEYS[derived]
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
    "AQFConfig",
    "apply_overrides",
    "load_config",
    "from_dict",
    "to_dict",
    "dump_yaml",
    "list_presets",
    "parse_override",
    "config_dir",
    "packaged_path",
    "merge_trees",
    "read_preset_tree",
    "config_differences",
]
