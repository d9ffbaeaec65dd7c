"""Timestamp-level sample states from expert rollouts: clean samples along the expert's path and
recovery samples from perturbed poses with the expert's corrective chunk (DART-style noise
injection into the expert's execution)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aqf.data.chunks import ActionChunk, chunk_at
from aqf.data.configuration_data import SamplingConfig
from aqf.errors import UnreachableGoalError
from aqf.sim.configuration_sim import SimConfig
from aqf.sim.episodes import ObjectNavEpisode
from aqf.sim.expert import ExpertRollout, run_expert
from aqf.sim.robot import Pose
from aqf.sim.world import World


@dataclass
class SampleState:
    """One timestamp: where the robot is and what the expert does over the next H steps.

    ``step`` is the sim-step index on the clean expert rollout where the sample (or, for a
    recovery sample, its perturbation) starts; ``time_s`` the matching time."""

    episode_id: str
    kind: str  # "expert" | "recovery"
    step: int
    time_s: float
    pose: Pose
    chunk: ActionChunk


def chunk_stride(sim: SimConfig) -> int:
    """Sim steps per chunk step (waypoint_dt / sim_dt)."""
    return max(1, int(round(sim.controller.waypoint_dt / sim.robot.sim_dt)))


def _remaining(world: World, category: str, poses: np.ndarray) -> np.ndarray:
    return world.grid.distances_at(world.goals(category).field, np.asarray(poses)[:, :2])


def expert_chunk(
    world: World, pose: Pose, category: str, sim: SimConfig, horizon: int, start_distance: float
) -> ActionChunk:
    """What the expert does over the next ``horizon`` steps from ``pose`` (it replans from there):
    the corrective chunk of a recovery sample, and the oracle's action in closed-loop evaluation.
    Raises UnreachableGoalError when no goal view point can be reached from ``pose``."""
    dt = sim.robot.sim_dt
    fix = run_expert(world, pose, category, max_time=horizon * sim.controller.waypoint_dt + dt)
    rem = _remaining(world, category, fix.poses)
    return chunk_at(fix.poses, 0, chunk_stride(sim), horizon, rem, start_distance)


def episode_states(
    world: World, ep: ObjectNavEpisode, sim: SimConfig, cfg: SamplingConfig, rng: np.random.Generator
) -> tuple[list[SampleState], ExpertRollout]:
    """Clean and recovery sample states of one episode (clean first, in time order)."""
    start = Pose(*ep.start)
    roll = run_expert(world, start, ep.object_category, max_time=cfg.max_episode_s)
    dt = sim.robot.sim_dt
    stride = chunk_stride(sim)
    rem = _remaining(world, ep.object_category, roll.poses)
    d0 = float(ep.geodesic_distance)
    every = max(1, int(round(cfg.sample_every_s / dt)))
    T = len(roll.poses)
    steps = list(range(0, T, every))
    if steps[-1] != T - 1:
        steps.append(T - 1)  # the final pose: the stop sample
    states = [
        SampleState(
            ep.episode_id,
            "expert",
            t,
            t * dt,
            Pose(*roll.poses[t]),
            chunk_at(roll.poses, t, stride, cfg.horizon, rem, d0),
        )
        for t in steps
    ]
    n_rec = cfg.recovery_ratio / (1.0 - cfg.recovery_ratio) * len(states)
    n_rec = int(np.floor(n_rec) + (rng.random() < n_rec - np.floor(n_rec)))
    max_w = np.deg2rad(cfg.perturb_turn_deg_s)
    for _ in range(n_rec):
        t = steps[int(rng.integers(max(1, len(steps) - 1)))]
        robot = world.make_robot(Pose(*roll.poses[t]))
        v = float(rng.uniform(0.0, sim.robot.max_speed)) if rng.random() < 0.7 else 0.0
        w = float(rng.uniform(-max_w, max_w))
        for _ in range(int(round(cfg.perturb_s / dt))):
            robot.step(v, w)
        p = Pose(robot.pose.x, robot.pose.y, robot.pose.yaw)
        try:
            chunk = expert_chunk(world, p, ep.object_category, sim, cfg.horizon, d0)
        except UnreachableGoalError:
            continue
        states.append(SampleState(ep.episode_id, "recovery", t, t * dt, p, chunk))
    return states, roll
