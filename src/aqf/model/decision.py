"""What an agent sees and decides at one control step, torch-free (the client imports it).

:class:`Observation` goes in, :class:`Decision` comes out; :class:`Agent` is anything mapping a
batch of the first to the second (:class:`aqf.model.agent.PolicyAgent` the trained policy,
:mod:`aqf.eval.agents` the scripted ones, :class:`aqf.serve.client.RemoteAgent` a remote one).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from aqf.data.grammar import Instruction


@dataclass
class Observation:
    """What an agent gets at one control step.

    ``instruction`` is set in the given-instructions mode (the agent must condition on it);
    ``seed`` seeds this step's sampling noise; ``oracle`` (an :class:`~aqf.eval.oracle.OracleLabel`
    or None) is privileged information that only scripted reference agents read."""

    rgb: np.ndarray
    task: str
    seed: int
    instruction: str | None = None
    oracle: object | None = None


@dataclass
class Decision:
    instruction: str  # the conditioning instruction (generated or given)
    generated: bool
    ood: bool
    parsed: Instruction | None
    samples: np.ndarray  # (N, H, 4) metres, local frame
    chosen: int
    timings: dict = field(default_factory=dict)  # seconds, this observation's share of the batch
    mask: np.ndarray | None = None  # (H,) valid steps of the chosen trajectory (None: all)

    @property
    def trajectory(self) -> np.ndarray:
        return self.samples[self.chosen]


class Agent(Protocol):
    name: str

    def act(self, observations: list[Observation]) -> list[Decision]: ...
