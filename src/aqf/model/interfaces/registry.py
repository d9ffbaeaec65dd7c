"""The interface registry: every action-facing interface by name, with what the rest of the
framework needs to know about it (its config class, its module, how tables name it, its ablations).

The CLI (``--interface``), the config check of ``policy.interface``, training, evaluation,
``aqf reproduce`` and the reports read it, so adding an interface is one folder (a config dataclass
and an ``nn.Module``) plus one :func:`register_interface` call::

    register_interface(InterfaceSpec(
        name="gated_pool", display_name="Gated pooling", short_name="GP",
        config_cls=GatedPoolConfig, model="my_package.gated_pool:GatedPool"))

The config class subclasses :class:`~.configuration_interfaces.AttentionStackConfig` (the model
reads ``d_model`` and ``visual_source``); the module is built as ``Model(cfg, d_image, d_text)`` and
maps a :class:`~aqf.model.parse_pack.ParsePack` to an
:class:`~.modeling_interfaces.InterfaceOutput` (``forward(pack, need_weights=False)``). Settings of
an interface that is not built in live under ``policy.registered.<name>`` (a mapping of its config
fields). The model is named as ``"module:Class"`` so that reading a config never imports torch.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any, Callable

from aqf.errors import ConfigError
from aqf.model.interfaces.configuration_interfaces import ABLATIONS, ActionQFormerConfig, DirectFusionConfig


@dataclass(frozen=True)
class InterfaceSpec:
    """One registered interface. ``ablations``: name -> config overrides (``policy.interface=NAME``
    is added by :func:`ablation_overrides`), the variants ``aqf reproduce --full`` evaluates."""

    name: str
    display_name: str
    short_name: str
    config_cls: type
    model: str | type
    ablations: dict[str, tuple[str, ...]] = field(default_factory=dict)
    describe: Callable[[Any], list[str]] | None = None  # config -> tags a table adds ("query-only")

    def model_cls(self) -> type:
        if not isinstance(self.model, str):
            return self.model
        module, _, attr = self.model.partition(":")
        return getattr(importlib.import_module(module), attr)


_REGISTRY: dict[str, InterfaceSpec] = {}


def register_interface(spec: InterfaceSpec, replace: bool = False) -> InterfaceSpec:
    """Adds ``spec``; a second interface or ablation under a taken name is refused unless ``replace``."""
    if not spec.name.isidentifier():
        raise ConfigError(f"interface name '{spec.name}' must be a Python identifier")
    taken = {a: s.name for s in _REGISTRY.values() if s.name != spec.name for a in s.ablations}
    clash = [a for a in spec.ablations if a in taken or a in _REGISTRY or a == spec.name]
    if (spec.name in _REGISTRY and not replace) or clash:
        raise ConfigError(f"interface '{spec.name}' or its ablations {clash or ''} are already registered")
    _REGISTRY[spec.name] = spec
    return spec


def unregister_interface(name: str) -> None:
    """Removes a registered interface (built-in ones cannot be removed)."""
    if name in BUILT_IN_NAMES:
        raise ConfigError(f"interface '{name}' is built in")
    _REGISTRY.pop(name, None)


def interface_names() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def interface_spec(name: str) -> InterfaceSpec:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ConfigError(f"unknown interface '{name}' (registered: {', '.join(_REGISTRY)})") from None


def spec_for_config(cfg: Any) -> InterfaceSpec:
    """The interface whose config class ``cfg`` is."""
    for spec in _REGISTRY.values():
        if type(cfg) is spec.config_cls:
            return spec
    raise TypeError(f"not a registered interface config: {type(cfg).__name__}")


def all_ablations() -> dict[str, tuple[str, ...]]:
    """Every registered ablation: name -> its full overrides (``policy.interface`` included)."""
    return {a: ablation_overrides(a) for s in _REGISTRY.values() for a in s.ablations}


def ablation_overrides(name: str) -> tuple[str, ...]:
    for spec in _REGISTRY.values():
        if name in spec.ablations:
            return (f"policy.interface={spec.name}", *spec.ablations[name])
    raise ConfigError(f"unknown ablation '{name}' (registered: {', '.join(all_ablations()) or 'none'})")


def display_name(name: str) -> str:
    """How tables name an interface or an ablation ("Action QFormer", "Action QFormer (query_only)")."""
    if name in _REGISTRY:
        return _REGISTRY[name].display_name
    for spec in _REGISTRY.values():
        if name in spec.ablations:
            return f"{spec.display_name} ({name})"
    return name


def _direct_fusion_tags(c: DirectFusionConfig) -> list[str]:
    """Direct fusion's visual source when it is not its default (the image latent), so that a
    study's two direct-fusion runs carry two names."""
    return ["vision encoder"] if c.visual_source != DirectFusionConfig().visual_source else []


def _action_qformer_tags(q: ActionQFormerConfig) -> list[str]:
    """The paper's ablations, read from the settings (reduced sizes only below the defaults)."""
    ref = ActionQFormerConfig()
    tags = []
    if q.visual_source != "vision_encoder":
        tags.append("image latent")
    if q.query_only:
        tags.append("query-only")
    if q.num_layers < ref.num_layers:
        tags.append(f"{q.num_layers} layers")
    if q.num_queries < ref.num_queries:
        tags.append(f"{q.num_queries} queries")
    return tags


BUILT_IN = (
    InterfaceSpec(
        "direct_fusion",
        "Direct Fusion",
        "DF",
        DirectFusionConfig,
        "aqf.model.interfaces.modeling_interfaces:DirectFusion",
        {},
        _direct_fusion_tags,
    ),
    InterfaceSpec(
        "action_qformer",
        "Action QFormer",
        "AQF",
        ActionQFormerConfig,
        "aqf.model.interfaces.modeling_interfaces:ActionQFormer",
        {
            name: tuple(o for o in overrides if not o.startswith("policy.interface="))
            for name, overrides in ABLATIONS.items()
        },
        _action_qformer_tags,
    ),
)
BUILT_IN_NAMES = tuple(s.name for s in BUILT_IN)
for _spec in BUILT_IN:
    register_interface(_spec)
