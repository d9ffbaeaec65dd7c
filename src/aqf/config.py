"""Typed configuration: dataclasses built from YAML presets plus dotted command-line overrides.

Each module owns the dataclass that configures it (``aqf.sim.configuration_sim`` for the simulator);
this file composes them into :class:`AQFConfig` and implements strict loading: an unknown key, a
wrong type or an invalid value is a :class:`ConfigError` that names the dotted key.

    cfg = load_config("tiny", ["sim.camera.width=128", "seed=3"])
"""

from __future__ import annotations

import difflib
import importlib.resources
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import yaml

from aqf.analysis.configuration_analysis import AnalysisConfig
from aqf.data.configuration_data import DataConfig
from aqf.errors import ConfigError
from aqf.eval.configuration_eval import EvalConfig
from aqf.model.configuration_backbone import BackboneConfig
from aqf.model.configuration_vla import PolicyConfig
from aqf.reproduce.configuration_reproduce import ReproduceConfig
from aqf.sim.configuration_sim import SimConfig
from aqf.train.configuration_train import TrainConfig
from aqf.typed_config import (  # noqa: F401 (the helpers, re-exported for callers of aqf.config)
    _get_attr_path,
    _set_attr_path,
    apply_overrides,
    config_differences,
    dump_yaml,
    from_dict,
    parse_override,
    to_dict,
)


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

    # Keys whose value follows another one (derived -> source). Config trees may carry them (run
    # records and checkpoints hold every field); a value that differs from its source is an error
    # (:func:`aqf.typed_config.from_dict`), not silently overridden.
    DERIVED_KEYS: ClassVar[dict[str, str]] = {"data.sampling.horizon": "policy.head.horizon"}

    def __post_init__(self) -> None:
        # numpy and torch seeds are unsigned 32-bit; a negative one fails deep inside a generator
        if not 0 <= self.seed <= 2**32 - 1:
            raise ConfigError(f"seed must be in 0..{2**32 - 1}, got {self.seed}")
        for derived, source in self.DERIVED_KEYS.items():
            _set_attr_path(self, derived, _get_attr_path(self, source))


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
