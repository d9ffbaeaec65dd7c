"""The scripted reference agents the evaluation drives beside the trained policy
(:class:`aqf.model.agent.PolicyAgent`): the oracle, a constant instruction, the visible-goal rule.

An agent maps a batch of :class:`~aqf.model.decision.Observation` to one
:class:`~aqf.model.decision.Decision` each (see :mod:`aqf.model.decision`).
"""

from __future__ import annotations

import numpy as np

from aqf.data.chunks import DEFAULT_HORIZON
from aqf.data.grammar import parse
from aqf.model.decision import Decision, Observation


def unicycle_chunk(v: float, w_deg: float, horizon: int = DEFAULT_HORIZON, dt: float = 0.5) -> np.ndarray:
    """(H, 4) local-frame chunk of constant forward speed ``v`` (m/s) and turn rate ``w_deg`` (deg/s)."""
    w = np.deg2rad(w_deg)
    t = dt * np.arange(1, horizon + 1)
    yaw = w * t
    if abs(w) < 1e-9:
        x, y = v * t, np.zeros_like(t)
    else:
        x, y = v / w * np.sin(yaw), v / w * (1 - np.cos(yaw))
    return np.stack([x, y, np.cos(yaw), np.sin(yaw)], axis=1)


class OracleAgent:
    """Follows the oracle: its instruction and the expert's chunk (the upper reference of the runner)."""

    name = "oracle"

    def __init__(self, num_samples: int = 8, horizon: int = DEFAULT_HORIZON) -> None:
        self.num_samples, self.horizon = num_samples, horizon

    def act(self, observations: list[Observation]) -> list[Decision]:
        out = []
        for o in observations:
            lab = o.oracle
            if lab is None:  # no reachable goal: hold still
                chunk, text = np.tile([0.0, 0.0, 1.0, 0.0], (self.horizon, 1)), "stop"
            else:
                chunk, text = lab.chunk.actions.astype(np.float64), lab.text
            text = o.instruction or text
            out.append(
                Decision(
                    text,
                    o.instruction is None,
                    False,
                    parse(text),
                    np.repeat(chunk[None], self.num_samples, 0),
                    0,
                    mask=None if lab is None else lab.chunk.mask.astype(bool),
                )
            )
        return out


class ConstantAgent:
    """Always says ``instruction`` and drives ``chunk`` (by default: "turn left" on a left arc)."""

    def __init__(self, instruction: str = "turn left", chunk: np.ndarray | None = None, num_samples: int = 8) -> None:
        self.instruction = instruction
        self.chunk = unicycle_chunk(0.25, 30.0) if chunk is None else np.asarray(chunk, dtype=np.float64)
        self.num_samples = num_samples
        self.name = f"constant:{instruction}"

    def act(self, observations: list[Observation]) -> list[Decision]:
        return [
            Decision(
                o.instruction or self.instruction,
                o.instruction is None,
                parse(self.instruction) is None,
                parse(o.instruction or self.instruction),
                np.repeat(self.chunk[None], self.num_samples, 0),
                0,
            )
            for o in observations
        ]


class RuleAgent:
    """A scripted agent whose rule, :meth:`decide`, maps one observation to (instruction, (H, 4)
    chunk); a given instruction replaces the rule's, and every sample is the chunk."""

    def __init__(self, num_samples: int = 8, horizon: int = DEFAULT_HORIZON, dt: float = 0.5) -> None:
        self.num_samples, self.horizon, self.dt = num_samples, horizon, dt

    def decide(self, o: Observation) -> tuple[str, np.ndarray]:
        raise NotImplementedError

    def act(self, observations: list[Observation]) -> list[Decision]:
        out = []
        for o in observations:
            text, chunk = self.decide(o)
            text = o.instruction or text
            out.append(
                Decision(
                    text, o.instruction is None, False, parse(text), np.repeat(chunk[None], self.num_samples, 0), 0
                )
            )
        return out


class VisibleGoalAgent(RuleAgent):
    """The visible-goal rule: when an instance of the task's goal category is segmented in view
    (privileged, from the oracle's segmentation), turn towards it ("move towards the {goal}", a unicycle
    arc whose turn rate closes the bearing in 2 s), and call stop once it is within ``stop_distance``
    metres; otherwise "move forward". A floor that reads the frame perfectly but plans nothing."""

    name = "visible-goal rule"

    def __init__(
        self,
        stop_distance: float = 0.9,
        straight_deg: float = 10.0,
        num_samples: int = 8,
        horizon: int = DEFAULT_HORIZON,
        dt: float = 0.5,
    ) -> None:
        super().__init__(num_samples, horizon, dt)
        self.stop_distance, self.straight_deg = float(stop_distance), float(straight_deg)

    def decide(self, o: Observation) -> tuple[str, np.ndarray]:
        from aqf.data.grammar import OBJECT_NOUNS
        from aqf.data.tasks import parse_task

        category = parse_task(o.task)
        seen = [v for v in (getattr(o.oracle, "visible", None) or []) if v.category == category]
        if not seen:
            return "move forward", unicycle_chunk(0.5, 0.0, self.horizon, self.dt)
        goal = min(seen, key=lambda v: v.distance)
        if goal.distance <= self.stop_distance:
            return "stop", np.tile([0.0, 0.0, 1.0, 0.0], (self.horizon, 1))
        deg = float(np.rad2deg(goal.bearing))
        rate = 0.0 if abs(deg) <= self.straight_deg else float(np.clip(deg / 2.0, -90.0, 90.0))
        return f"move towards the {OBJECT_NOUNS[category][0]}", unicycle_chunk(0.4, rate, self.horizon, self.dt)


class RandomAgent(RuleAgent):
    """Drives a random unicycle arc (speed in [0, ``max_speed``] m/s, turn rate in
    [-``max_turn_deg``, ``max_turn_deg``] deg/s) and says stop with probability ``stop_prob``; its
    draws come from each observation's own seed, so a step's decision does not depend on which other
    episodes share the batch (the runner and a Gymnasium loop give the same episodes)."""

    name = "random"

    def __init__(
        self,
        max_speed: float = 0.5,
        max_turn_deg: float = 60.0,
        stop_prob: float = 0.05,
        num_samples: int = 8,
        horizon: int = DEFAULT_HORIZON,
        dt: float = 0.5,
    ) -> None:
        super().__init__(num_samples, horizon, dt)
        self.max_speed, self.max_turn_deg, self.stop_prob = float(max_speed), float(max_turn_deg), float(stop_prob)

    def decide(self, o: Observation) -> tuple[str, np.ndarray]:
        rng = np.random.default_rng([int(o.seed), 7411])
        v, w = rng.uniform(0.0, self.max_speed), rng.uniform(-self.max_turn_deg, self.max_turn_deg)
        text = "stop" if rng.random() < self.stop_prob else "move forward"
        return text, unicycle_chunk(v, w, self.horizon, self.dt)


def baseline_agents(num_samples: int = 8, horizon: int = DEFAULT_HORIZON, dt: float = 0.5) -> list:
    """The reference agents every closed-loop table shows beside the policies: the ceiling (the
    oracle), an image-blind floor (always "turn left" on a left arc) and the visible-goal rule."""
    left = ConstantAgent("turn left", unicycle_chunk(0.25, 30.0, horizon, dt), num_samples)
    left.name = "always turn left"
    return [OracleAgent(num_samples, horizon), left, VisibleGoalAgent(num_samples=num_samples, horizon=horizon, dt=dt)]
