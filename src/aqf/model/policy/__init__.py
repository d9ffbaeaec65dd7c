"""The policy side: projector, conditional diffusion head over the action chunk, progress head,
action normalisation."""

from aqf.model.policy.configuration_policy import SAMPLERS, DiffusionHeadConfig
from aqf.model.policy.denoiser import ConditionalUnet1D
from aqf.model.policy.modeling_policy import DiffusionPolicyHead, HeadLoss, make_schedulers, masked_mse, seeded_noise
from aqf.model.policy.processor_policy import ActionNormalizer, representative_index

__all__ = [
    "SAMPLERS",
    "ActionNormalizer",
    "ConditionalUnet1D",
    "DiffusionHeadConfig",
    "DiffusionPolicyHead",
    "HeadLoss",
    "make_schedulers",
    "masked_mse",
    "representative_index",
    "seeded_noise",
]
