"""Action-facing interfaces: the direct-fusion baseline and the Action QFormer (paper §3.2-3.3).

iface = build_interface(ActionQFormerConfig(), d_image=256, d_text=256)
out = iface(pack)          # InterfaceOutput; out.z (B, d_model) conditions the policy head
"""

from __future__ import annotations

from torch import nn

from aqf.model.interfaces.configuration_interfaces import (
    ABLATIONS,
    INTERFACES,
    VISUAL_SOURCES,
    ActionQFormerConfig,
    DirectFusionConfig,
)
from aqf.model.interfaces.modeling_interfaces import ActionQFormer, DirectFusion, InterfaceOutput


def build_interface(cfg: DirectFusionConfig | ActionQFormerConfig, d_image: int, d_text: int) -> nn.Module:
    """The interface that ``cfg`` configures (its type says which)."""
    if isinstance(cfg, DirectFusionConfig):
        return DirectFusion(cfg, d_image, d_text)
    if isinstance(cfg, ActionQFormerConfig):
        return ActionQFormer(cfg, d_image, d_text)
    raise TypeError(f"not an interface config: {type(cfg).__name__}")


__all__ = [
    "ABLATIONS",
    "INTERFACES",
    "VISUAL_SOURCES",
    "ActionQFormer",
    "ActionQFormerConfig",
    "DirectFusion",
    "DirectFusionConfig",
    "InterfaceOutput",
    "build_interface",
]
