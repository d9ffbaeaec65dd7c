"""Gradient routing (paper Table "Gradient settings", Supplement C.1): which parts of the inherited
multimodal pathway the *action* loss may update. One config value, ``train.policy.routing``:

============================ ===================================================================
``action_update_blocked``    reference: parse_pack detaches H_I (both sources) and H_S, so the
                             action loss reaches only the interface and the head
``lang_backbone_blocked``    H_S and the image latent are detached: the language model gets no
                             action gradient; the vision encoder still does through its own
                             tokens (the default visual source)
``vision_encoder_frozen``    the vision encoder's parameters are frozen (for every loss); the
                             action loss reaches the language model
``full_update``              nothing blocked
``block_image_route``        route level: H_I (both sources) detached; H_S still carries action
                             gradient into the language model and, through it, the vision encoder
``block_instruction_route``  route level: H_S detached; H_I still carries it
============================ ===================================================================

Everything is done with parse_pack detach flags and ``requires_grad`` on parameter groups; the
model itself is never edited. The language loss always trains what is not frozen.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from torch import nn

from aqf.errors import check_choice
from aqf.model.parse_pack import DetachFlags

ROUTINGS: tuple[str, ...] = (
    "action_update_blocked",
    "lang_backbone_blocked",
    "vision_encoder_frozen",
    "full_update",
    "block_image_route",
    "block_instruction_route",
)
# The four settings of the paper's mechanistic analysis (the route-level blocks are extra diagnostics).
PAPER_ROUTINGS: tuple[str, ...] = ROUTINGS[:4]
REFERENCE_ROUTING = "action_update_blocked"
PARAMETER_GROUPS: tuple[str, ...] = ("vision_encoder", "language_backbone", "interface", "head")

_DETACH = {
    "action_update_blocked": DetachFlags(image=True, image_latent=True, instruction=True),
    "lang_backbone_blocked": DetachFlags(image=False, image_latent=True, instruction=True),
    "vision_encoder_frozen": DetachFlags(),
    "full_update": DetachFlags(),
    "block_image_route": DetachFlags(image=True, image_latent=True, instruction=False),
    "block_instruction_route": DetachFlags(image=False, image_latent=False, instruction=True),
}


@dataclass(frozen=True)
class GradientRouting:
    """A routing setting: the detach flags parse_pack applies and whether the vision encoder is frozen."""

    name: str
    detach: DetachFlags = field(default_factory=DetachFlags)
    freeze_vision_encoder: bool = False

    @classmethod
    def from_name(cls, name: str) -> "GradientRouting":
        check_choice("gradient routing", name, ROUTINGS)
        return cls(name, _DETACH[name], name == "vision_encoder_frozen")


def backbone_group(param_name: str) -> str:
    """``vision_encoder`` for the Qwen2.5-VL vision tower (``...visual...``), else ``language_backbone``."""
    return "vision_encoder" if ".visual." in f".{param_name}." else "language_backbone"


def freeze_for_routing(backbone: nn.Module, routing: GradientRouting) -> int:
    """Sets ``requires_grad`` of the vision tower from the routing; returns how many tensors are frozen."""
    n = 0
    for name, p in backbone.named_parameters():
        if backbone_group(name) == "vision_encoder":
            p.requires_grad_(not routing.freeze_vision_encoder)
            n += int(routing.freeze_vision_encoder)
    return n
