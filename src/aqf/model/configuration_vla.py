"""Config of the navigation VLA's action side (``policy`` in the config): which interface, each
interface's settings and the diffusion policy head."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from aqf.errors import ConfigError
from aqf.errors import require as _check
from aqf.model.interfaces.configuration_interfaces import ActionQFormerConfig, DirectFusionConfig
from aqf.model.interfaces.registry import BUILT_IN_NAMES, interface_names, interface_spec
from aqf.model.policy.configuration_policy import DiffusionHeadConfig


@dataclass
class PolicyConfig:
    """``interface``: a registered interface (:mod:`aqf.model.interfaces.registry`; built in:
    ``direct_fusion``, ``action_qformer``); ``direct_fusion`` / ``action_qformer``: the built-in ones'
    settings; ``registered``: the settings of other registered interfaces, by name (a mapping of
    their config fields). Only the chosen interface is built. ``head``: the diffusion policy head."""

    interface: str = "action_qformer"
    direct_fusion: DirectFusionConfig = field(default_factory=DirectFusionConfig)
    action_qformer: ActionQFormerConfig = field(default_factory=ActionQFormerConfig)
    registered: dict[str, dict[str, Any]] = field(default_factory=dict)
    head: DiffusionHeadConfig = field(default_factory=DiffusionHeadConfig)

    def __post_init__(self) -> None:
        _check(
            self.interface in interface_names(),
            f"unknown policy.interface '{self.interface}' (choose from {', '.join(interface_names())})",
        )
        _ = self.interface_config  # a registered interface's settings are checked now, not when it is built

    @property
    def interface_config(self) -> Any:
        """The chosen interface's config object."""
        if self.interface in BUILT_IN_NAMES:  # they keep their own sections
            return getattr(self, self.interface)
        spec = interface_spec(self.interface)
        settings = self.registered.get(self.interface, {})
        try:
            return spec.config_cls(**settings)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"policy.registered.{self.interface}: {exc}") from None
