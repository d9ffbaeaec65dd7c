"""Evaluation metrics as pure functions of per-step and per-episode records.

Closed-loop metrics (paper §4.2, Tables "Full perception-to-instruction-to-action results" and its
raw-count twin), each per scenario:

* **instruction direction**: over control steps with a generated instruction and an oracle label,
  the share whose direction equals the oracle's. An OOD generation is judged by the longest word
  prefix that parses (:func:`recovered_direction`) — the paper counts the direction of garbled but
  readable outputs too — and is wrong when nothing parses;
* **instruction OOD rate**: over generated steps, the share that fails the grammar (or misses a
  boundary token);
* **action direction**: over control steps, whether the chosen trajectory's direction
  (:func:`aqf.data.semantics.trajectory_direction`) equals the *reference* direction: the
  conditioning instruction's direction, or the oracle's when that instruction has none;
* **collisions**: per episode (mean with a bootstrap interval) and the total count;
* **task success** (Habitat rule: the agent stops within the success distance of a goal view
  point), **SPL** and the final **distance to goal**.

Intervals are at the unit of independence (:mod:`aqf.stats`): task success is one outcome per
episode (Wilson over episodes); the step rates (instruction direction, OOD, action direction)
pool correlated control steps, so their intervals come from a cluster bootstrap over episodes,
and each keeps its per-episode counts (``clusters``: ``[k, n]`` per episode) so that pooled and
compared rates are resampled the same way. Means over episodes have percentile-bootstrap
intervals. ``endings`` counts how the episodes ended (success, stopped short by a ``stop``
instruction or by standing still, time-out, crash), and how many had a collision.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from aqf.data.grammar import DirectionContext, Instruction, direction, longest_parsing_prefix
from aqf.data.labeler import compatible_direction
from aqf.data.semantics import MotionSemantics
from aqf.errors import AQFError
from aqf.sim.world import spl  # noqa: F401  (SPL, as Habitat computes it, lives with the success rule)
from aqf.stats import Z95, cluster_rate_of, wilson_interval, wilson_rate


@dataclass(frozen=True)
class Rate:
    """``k`` of ``n`` with a Wilson interval; ``value`` is NaN when ``n`` is 0."""

    k: int
    n: int
    value: float
    lo: float
    hi: float

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Mean:
    """Mean of ``n`` values with a bootstrap interval and their ``total``."""

    n: int
    value: float
    lo: float
    hi: float
    total: float

    def as_dict(self) -> dict:
        return asdict(self)


def rate(k: int, n: int, z: float = Z95) -> Rate:
    lo, hi = wilson_interval(int(k), int(n), z)
    return Rate(int(k), int(n), (k / n) if n else float("nan"), lo, hi)


def bootstrap_mean(values, n_boot: int = 2000, seed: int = 0, level: float = 0.95) -> Mean:
    """Mean with a percentile-bootstrap interval (resampling the values with replacement)."""
    x = np.asarray(list(values), dtype=np.float64)
    if x.size == 0:
        return Mean(0, float("nan"), float("nan"), float("nan"), 0.0)
    if x.size == 1:  # one value: no interval
        return Mean(1, float(x[0]), float("nan"), float("nan"), float(x[0]))
    if np.all(x == x[0]):
        return Mean(int(x.size), float(x[0]), float(x[0]), float(x[0]), float(x.sum()))
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(n_boot, x.size))].mean(axis=1)
    a = (1.0 - level) / 2
    return Mean(
        int(x.size), float(x.mean()), float(np.quantile(means, a)), float(np.quantile(means, 1 - a)), float(x.sum())
    )


def recovered_instruction(text: str) -> Instruction | None:
    """The instruction a generated text carries (:func:`aqf.data.grammar.longest_parsing_prefix`)."""
    return longest_parsing_prefix(text)


def recovered_direction(text: str, context: DirectionContext | None = None) -> str | None:
    instr = recovered_instruction(text)
    return None if instr is None else direction(instr, context)


def direction_correct(predicted: str | None, reference: str | None) -> bool:
    """A direction is correct when it is resolved and equals the reference."""
    return predicted is not None and reference is not None and predicted == reference


def reference_direction(instruction_direction: str | None, oracle_direction: str | None) -> str | None:
    """What the action is judged against: the conditioning instruction's direction, else the oracle's."""
    return instruction_direction if instruction_direction is not None else oracle_direction


def motion_agrees(
    instr: Instruction | None, instr_direction: str | None, motion: MotionSemantics, reference: str | None
) -> bool:
    """Whether a trajectory with ``motion`` semantics goes the way it should: for a resolved object
    template by the labeler's compatibility rule (a straight landmark with a slight veer is fine,
    see :func:`aqf.data.labeler.compatible_direction`), else its direction equals ``reference``."""
    if instr is not None and instr.family == "object" and instr_direction is not None:
        return compatible_direction(instr.template, instr_direction, motion)
    return direction_correct(motion.direction, reference)


def instruction_agrees(
    instr: Instruction | None,
    instr_direction: str | None,
    oracle_direction: str | None,
    oracle_motion: MotionSemantics | None,
) -> bool:
    """Whether a generated instruction points the way the oracle goes: same direction, or an object
    template the labeler could have used for the oracle's next motion."""
    if direction_correct(instr_direction, oracle_direction):
        return True
    return (
        oracle_motion is not None
        and instr is not None
        and instr.family == "object"
        and instr_direction is not None
        and compatible_direction(instr.template, instr_direction, oracle_motion)
    )


# --------------------------------------------------------------------------- aggregation
ENDING_TITLES = {
    "success": "success",
    "stopped_by_instruction": "stopped short (a 'stop' instruction)",
    "stopped_still": "stopped short (standing still)",
    "timeout": "time-out (step or time cap)",
    "failed": "crashed",
}
ENDINGS = tuple(ENDING_TITLES)


def episode_ending(e: dict) -> str:
    """How one episode ended (:data:`ENDINGS`): a success, a stop away from the goal (by the
    instruction's ``stop`` or by the still-trajectory rule), the step or time cap, or a crash."""
    if e.get("failed"):
        return "failed"
    if e.get("success"):
        return "success"
    if e.get("called_stop") or e.get("end_reason") == "stop":
        return "stopped_still" if e.get("stop_rule") == "still" else "stopped_by_instruction"
    return "timeout"


def episode_endings(episodes: list[dict]) -> dict:
    """Counts of :func:`episode_ending` over ``episodes`` plus ``with_collision`` (episodes with at
    least one collision; collisions do not end an episode)."""
    out = dict.fromkeys(ENDINGS, 0)
    for e in episodes:
        out[episode_ending(e)] += 1
    out["with_collision"] = sum(int(e.get("collisions", 0)) > 0 for e in episodes)
    return out


def step_rate(steps: list[dict], field: str, seed: int = 0) -> dict:
    """The rate of ``bool(step[field])`` over control ``steps`` with its cluster-bootstrap interval
    over episodes (:func:`aqf.stats.cluster_rate`) and the per-episode counts ``clusters``."""
    missing = sum("episode_id" not in s for s in steps)
    if missing:
        raise AQFError(
            f"{missing} of {len(steps)} step records have no episode_id (written by an older version): "
            "rerun the evaluation into a new folder"
        )
    est, clusters = cluster_rate_of(steps, "episode_id", lambda s: bool(s[field]), "episodes", seed=seed)
    return {**est.as_dict(), "clusters": clusters}


def scenario_metrics(episodes: list[dict], steps: list[dict], seed: int = 0) -> dict:
    """Closed-loop metrics of one group of episodes (usually one model x scenario x mode).

    ``episodes``: per-episode records with ``success``, ``spl``, ``collisions``,
    ``distance_to_goal``, ``failed``; ``steps``: per-step records with ``generated``, ``ood``,
    ``instruction_direction_correct`` (None when there is no oracle label) and
    ``action_direction_correct`` (None when there is no reference), see :mod:`aqf.eval.closed_loop`.
    Failed (crashed) episodes count as unsuccessful; they are also counted under ``failed``.
    """
    gen = [s for s in steps if s.get("generated")]
    judged = [s for s in gen if s.get("instruction_direction_correct") is not None]
    act = [s for s in steps if s.get("action_direction_correct") is not None]
    done = list(episodes)
    return {
        "episodes": len(done),
        "failed": sum(bool(e.get("failed")) for e in done),
        "control_steps": len(steps),
        "instruction_direction": step_rate(judged, "instruction_direction_correct", seed),
        "instruction_ood": step_rate(gen, "ood", seed),
        "action_direction": step_rate(act, "action_direction_correct", seed),
        "collisions": bootstrap_mean([e.get("collisions", 0) for e in done], seed=seed).as_dict(),
        "success": wilson_rate(sum(bool(e.get("success")) for e in done), len(done), "episodes").as_dict(),
        "endings": episode_endings(done),
        "spl": bootstrap_mean([e.get("spl", 0.0) for e in done], seed=seed + 1).as_dict(),
        "distance_to_goal": bootstrap_mean(
            [
                e["distance_to_goal"]
                for e in done
                if e.get("distance_to_goal") is not None and np.isfinite(e["distance_to_goal"])
            ],
            seed=seed + 2,
        ).as_dict(),
        "stopped": sum(bool(e.get("called_stop")) for e in done),
        "stopped_by": {rule: sum(e.get("stop_rule") == rule for e in done) for rule in ("instruction", "still")},
        "median_control_steps": float(np.median([e.get("control_steps", 0) for e in done])) if done else float("nan"),
    }
