"""Config of the navigation VLA's action side (``policy`` in the config): which interface, each
interface's settings and the diffusion policy head."""

from __future__ import annotations

from dataclasses import dataclass, field

from aqf.errors import require as _check
from aqf.model.interfaces.configuration_interfaces import INTERFACES, ActionQFormerConfig, DirectFusionConfig
from aqf.model.policy.configuration_policy import DiffusionHeadConfig


@dataclass
class PolicyConfig:
    """``interface``: ``direct_fusion`` or ``action_qformer``; ``direct_fusion`` / ``action_qformer``:
    their settings (only the chosen one is built); ``head``: the diffusion policy head."""

    interface: str = "action_qformer"
    direct_fusion: DirectFusionConfig = field(default_factory=DirectFusionConfig)
    action_qformer: ActionQFormerConfig = field(default_factory=ActionQFormerConfig)
    head: DiffusionHeadConfig = field(default_factory=DiffusionHeadConfig)

    def __post_init__(self) -> None:
        _check(
            self.interface in INTERFACES,
            f"unknown policy.interface '{self.interface}' (choose from {', '.join(INTERFACES)})",
        )

    @property
    def interface_config(self) -> DirectFusionConfig | ActionQFormerConfig:
        return getattr(self, self.interface)
