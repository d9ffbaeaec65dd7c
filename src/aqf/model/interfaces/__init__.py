"""Action-facing interfaces: the direct-fusion baseline and the Action QFormer (paper §3.2-3.3).

iface = build_interface(ActionQFormerConfig(), d_image=256, d_text=256)
out = iface(pack)          # InterfaceOutput; out.z (B, d_model) conditions the policy head
"""

from __future__ import annotations

from torch import nn

from aqf.model.interfaces.configuration_interfaces import (
    ABLATIONS,
    VISUAL_SOURCES,
    ActionQFormerConfig,
    AttentionStackConfig,
    DirectFusionConfig,
)
from aqf.model.interfaces.modeling_interfaces import ActionQFormer, DirectFusion, InterfaceOutput
from aqf.model.interfaces.registry import (
    InterfaceSpec,
    all_ablations,
    display_name,
    interface_names,
    interface_spec,
    register_interface,
    spec_for_config,
    unregister_interface,
)


def build_interface(cfg, d_image: int, d_text: int) -> nn.Module:
    """The registered interface that ``cfg`` configures (its type says which)."""
    return spec_for_config(cfg).model_cls()(cfg, d_image, d_text)


__all__ = [
    "ABLATIONS",
    "AttentionStackConfig",
    "InterfaceSpec",
    "VISUAL_SOURCES",
    "all_ablations",
    "display_name",
    "interface_names",
    "interface_spec",
    "register_interface",
    "spec_for_config",
    "unregister_interface",
    "ActionQFormer",
    "ActionQFormerConfig",
    "DirectFusion",
    "DirectFusionConfig",
    "InterfaceOutput",
    "build_interface",
]
