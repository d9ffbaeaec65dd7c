"""The closed-loop runner: many ObjectNav episodes stepped together, one batched agent call per
control step (DESIGN §6, paper §4.2).

Per control step of every running episode:

1. render the first-person frame (sensor noise seeded by (seed, episode, step));
2. label the state with the :class:`~aqf.eval.oracle.Oracle` (reference direction; the given
   instruction in the given mode; skipped in a generated run with ``score`` off);
3. the agent returns the conditioning instruction and N trajectories; the medoid is chosen;
4. the agent calls stop, and the episode ends, when the conditioning instruction's longest parsing
   prefix is ``stop`` (rule ``instruction``; the prefix rule of the direction metrics), or when
   ``stop_on_still`` is on and the chosen trajectory's motion over the label horizon is under the
   labeler's stop threshold (rule ``still``); the logs record which rule stopped each episode.
   Otherwise the controller executes the first ``execute_steps`` waypoints (stopping early at a
   collision, which is counted);
5. the episode also ends after ``max_control_steps`` steps or ``max_episode_s`` simulated seconds
   (without a stop call, i.e. unsuccessfully).

An exception inside one environment (a start pose inside an obstacle, a render failure, a bad
trajectory) ends that episode as ``failed`` with the reason; the others go on. Every step is one
JSON record (see :func:`step_record`), enough to replay the episode.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from aqf.data.configuration_data import DataConfig
from aqf.data.grammar import direction, longest_parsing_prefix
from aqf.data.semantics import MotionThresholds, motion_semantics
from aqf.data.tasks import task_text
from aqf.eval.configuration_eval import ClosedLoopConfig
from aqf.eval.metrics import instruction_agrees, motion_agrees, recovered_instruction, reference_direction
from aqf.eval.oracle import Oracle, OracleLabel
from aqf.model.decision import Agent, Decision, Observation
from aqf.sim.configuration_sim import SimConfig
from aqf.sim.episodes import ObjectNavEpisode
from aqf.sim.robot import Pose
from aqf.sim.world import World, spl


def episode_key(ep: ObjectNavEpisode) -> int:
    """A stable integer of an episode id (seeds its random streams)."""
    return zlib.crc32(ep.episode_id.encode())


def episode_task(ep: ObjectNavEpisode, seed: int) -> str:
    """The task text an episode is run with (one phrasing of its goal, drawn from the run's seed)."""
    return task_text(ep.object_category, np.random.default_rng([seed, episode_key(ep), 1]))


def step_rng(seed: int, ep: ObjectNavEpisode, step: int, stream: int) -> np.random.Generator:
    """The random stream of one control step: ``stream`` 2 = sensor noise of the frame, 3 = the
    oracle's labeler."""
    return np.random.default_rng([seed, episode_key(ep), int(step), stream])


def sample_seed(seed: int, ep: ObjectNavEpisode, step: int) -> int:
    """The seed of one control step's sampling noise (``Observation.seed``)."""
    return int(np.random.SeedSequence([seed, episode_key(ep), int(step), 4]).generate_state(1)[0] >> 1)


@dataclass
class _Env:
    ep: ObjectNavEpisode
    world: World
    task: str
    robot: object
    mode: str
    step: int = 0
    sim_time: float = 0.0
    called_stop: bool = False
    stop_rule: str | None = None
    trail: list = field(default_factory=list)
    end_reason: str | None = None
    failure: str | None = None


@dataclass
class ClosedLoopResult:
    episodes: list[dict]
    steps: list[dict]
    seconds: float
    timings: dict  # stage -> total seconds over all control steps


def _round(a, nd: int = 4):
    return np.round(np.asarray(a, dtype=np.float64), nd).tolist()


def step_record(
    env: _Env,
    pose: Pose,
    d: Decision | None,
    oracle: OracleLabel | None,
    timings: dict,
    th: MotionThresholds,
    horizon_steps: int | None = None,
) -> dict:
    """The per-step log entry (pose before acting, instructions, OOD, directions, trajectories).
    Trajectories are judged over their first ``horizon_steps`` steps, the part an instruction
    describes (``data.labeler.horizon_steps``; all when None)."""
    rec = {
        "episode_id": env.ep.episode_id,
        "scenario": env.ep.scenario,
        "mode": env.mode,
        "step": env.step,
        "time_s": round(env.sim_time, 3),
        "pose": _round([pose.x, pose.y, pose.yaw]),
        "oracle_instruction": None if oracle is None else oracle.text,
        "oracle_direction": None if oracle is None else oracle.direction,
    }
    if d is not None:
        instr = d.parsed if d.parsed is not None else recovered_instruction(d.instruction)
        ctx = oracle.context if oracle is not None else None
        instr_dir = None if instr is None else direction(instr, ctx)
        k = len(d.trajectory) if horizon_steps is None else int(horizon_steps)
        motion = motion_semantics(d.trajectory[:k, :4], None if d.mask is None else d.mask[:k], th)
        ref = reference_direction(instr_dir, rec["oracle_direction"])
        instr_ok = None
        if d.generated and oracle is not None:
            instr_ok = instruction_agrees(
                instr,
                instr_dir,
                oracle.direction,
                motion_semantics(oracle.chunk.actions[:k], oracle.chunk.mask[:k], th),
            )
        rec.update(
            {
                "instruction": d.instruction,
                "generated": d.generated,
                "ood": d.ood,
                "instruction_direction": instr_dir,
                "instruction_direction_correct": instr_ok,
                "trajectory_direction": motion.direction,
                "trajectory_template": motion.template,
                "reference_direction": ref,
                "action_direction_correct": None if ref is None else motion_agrees(instr, instr_dir, motion, ref),
                "chosen": d.chosen,
                "trajectory": _round(d.trajectory, 3),
                "samples": _round(d.samples, 3),
            }
        )
    rec["timings_ms"] = {k: round(1e3 * v, 3) for k, v in timings.items()}
    return rec


def stop_rule(d: Decision, th: MotionThresholds, horizon_steps: int | None, stop_on_still: bool) -> str | None:
    """Which stop rule ``d`` triggers: ``instruction`` (its longest parsing prefix is ``stop``),
    ``still`` (the chosen trajectory's first ``horizon_steps`` steps move less than the stop
    threshold; only with ``stop_on_still``), or None."""
    instr = longest_parsing_prefix(d.instruction)
    if instr is not None and instr.template == "stop":
        return "instruction"
    if stop_on_still:
        # the motion the controller would execute: padded steps repeat the last pose, so the mask is
        # not needed (an expert chunk whose motion ends within its first step is fully masked)
        traj = np.asarray(d.trajectory)[:, :4]
        k = len(traj) if horizon_steps is None else int(horizon_steps)
        if motion_semantics(traj[:k], None, th).template == "stop":
            return "still"
    return None


def _end_record(env: _Env, scenario_index: int) -> dict:
    ep, w = env.ep, env.world
    xy = env.robot.pose.xy if env.robot is not None else np.asarray(ep.start[:2])
    d_goal = float(w.distance_to_goal(ep.object_category, xy)) if w is not None else float("nan")
    success = bool(env.called_stop and env.failure is None and w.is_success(ep.object_category, xy))
    travelled = float(env.robot.path_length) if env.robot is not None else 0.0
    return {
        "episode_id": ep.episode_id,
        "scene_id": ep.scene_id,
        "scenario": ep.scenario,
        "mode": env.mode,
        "index": scenario_index,
        "object_category": ep.object_category,
        "task": env.task,
        "success": success,
        "spl": spl(success, ep.geodesic_distance, travelled),
        "collisions": int(env.robot.collisions) if env.robot else 0,
        "distance_to_goal": d_goal if np.isfinite(d_goal) else None,
        "start_distance": ep.geodesic_distance,
        "path_length": travelled,
        "control_steps": env.step,
        "sim_time_s": round(env.sim_time, 3),
        "called_stop": env.called_stop,
        "stop_rule": env.stop_rule,
        "end_reason": env.end_reason,
        "failed": env.failure is not None,
        "failure": env.failure,
        "trail": _round(env.trail, 3),
    }


def run_closed_loop(
    agent: Agent,
    episodes: list[ObjectNavEpisode],
    worlds: dict[str, World],
    sim: SimConfig,
    data: DataConfig,
    ccfg: ClosedLoopConfig,
    mode: str,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
) -> ClosedLoopResult:
    """Runs ``episodes`` (scenes in ``worlds`` by scene id) with ``agent`` in ``mode`` (generated |
    given); ``sim`` and ``data`` are the simulator and labeler settings (those the policy was
    trained with). ``progress(n)`` is called as
    episodes finish."""
    # the oracle labels states for the metrics (and gives the given-mode instruction); an unscored
    # generated run (ccfg.score false) is what a deployed robot runs
    score = ccfg.score or mode == "given"
    oracle = Oracle(sim, data)
    queue = list(enumerate(episodes))
    running: list[tuple[int, _Env]] = []
    ep_records: list[dict | None] = [None] * len(episodes)
    steps: list[dict] = []
    totals: dict[str, float] = {}
    t_start = time.perf_counter()
    clock = time.perf_counter

    def add_time(key: str, v: float, tm: dict) -> None:
        tm[key] = tm.get(key, 0.0) + v
        totals[key] = totals.get(key, 0.0) + v

    def finish(i: int, env: _Env, reason: str | None = None, failure: str | None = None) -> None:
        env.end_reason = env.end_reason or reason
        if failure is not None:
            env.failure, env.end_reason = failure, "failed"
        ep_records[i] = _end_record(env, i)
        if progress:
            progress(1)

    while queue or running:
        while queue and len(running) < ccfg.envs:
            i, ep = queue.pop(0)
            env = _Env(
                ep,
                worlds.get(ep.scene_id),
                episode_task(ep, seed),
                None,
                mode,
            )
            try:
                if env.world is None:
                    raise KeyError(f"no world for scene '{ep.scene_id}'")
                env.robot = env.world.make_robot(Pose(*ep.start))
                env.trail.append(env.robot.pose.as_array())
                running.append((i, env))
            except Exception as exc:  # noqa: BLE001 — a broken environment fails its episode, not the run
                finish(i, env, failure=f"{type(exc).__name__}: {exc}")
        if not running:
            break
        obs, ok, labels, tms = [], [], [], []
        for i, env in running:
            tm: dict[str, float] = {}
            try:
                p = Pose(*env.robot.pose.as_array())
                t0 = clock()
                rgb = env.world.renderer(seed=seed).rgb(p.x, p.y, p.yaw, rng=step_rng(seed, env.ep, env.step, 2))
                add_time("render", clock() - t0, tm)
                lab = None
                if score:
                    t0 = clock()
                    lab = oracle.label(
                        env.world,
                        p,
                        env.ep.object_category,
                        env.task,
                        env.ep.geodesic_distance,
                        step_rng(seed, env.ep, env.step, 3),
                    )
                    add_time("oracle", clock() - t0, tm)
                if mode == "given" and lab is None:
                    raise RuntimeError("the oracle has no instruction: no goal view point is reachable from here")
                instr = lab.text if mode == "given" else None
                obs.append(
                    Observation(
                        rgb,
                        env.task,
                        sample_seed(seed, env.ep, env.step),
                        instr,
                        lab,
                    )
                )
                ok.append((i, env, p))
                labels.append(lab)
                tms.append(tm)
            except Exception as exc:  # noqa: BLE001
                finish(i, env, failure=f"{type(exc).__name__}: {exc}")
        t0 = clock()
        decisions = agent.act(obs) if obs else []
        t_agent = clock() - t0
        still = []
        for (i, env, p), d, lab, tm in zip(ok, decisions, labels, tms):
            for k, v in d.timings.items():
                add_time(k, v, tm)
            if not d.timings:
                add_time("agent", t_agent / max(1, len(obs)), tm)
            try:
                rule = stop_rule(d, data.motion, data.labeler.horizon_steps, ccfg.stop_on_still)
                if rule is not None:
                    env.called_stop, env.stop_rule = True, rule
                    steps.append(
                        step_record(env, p, d, lab, tm, data.motion, data.labeler.horizon_steps)
                        | {"trail_index": len(env.trail) - 1, "stop_rule": rule}
                    )
                    env.step += 1
                    finish(i, env, "stop")
                    continue
                trail_index = len(env.trail) - 1
                t0 = clock()
                res = env.world.controller.execute(env.robot, d.trajectory, ccfg.execute_steps)
                add_time("simulator", clock() - t0, tm)
                env.sim_time += res.sim_steps * sim.robot.sim_dt
                env.trail.extend(res.reached)
                rec = step_record(env, p, d, lab, tm, data.motion, data.labeler.horizon_steps)
                rec.update(
                    {
                        "trail_index": trail_index,
                        "collided": bool(res.collided),
                        "collisions": int(env.robot.collisions),
                        "executed": _round(res.poses[-1], 4),
                    }
                )
                steps.append(rec)
                env.step += 1
                if env.step >= ccfg.max_control_steps:
                    finish(i, env, "step_cap")
                elif env.sim_time >= ccfg.max_episode_s:
                    finish(i, env, "time_cap")
                else:
                    still.append((i, env))
            except Exception as exc:  # noqa: BLE001
                finish(i, env, failure=f"{type(exc).__name__}: {exc}")
        running = still
    name = getattr(agent, "name", type(agent).__name__)
    return ClosedLoopResult(
        [dict(r, agent=name) for r in ep_records if r is not None], steps, time.perf_counter() - t_start, totals
    )
