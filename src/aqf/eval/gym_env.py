"""The closed-loop scenarios as a Gymnasium environment (``aqf/ObjectNav-v0``), so outside agents,
RL libraries and evaluation harnesses can drive the simulator without ``aqf`` commands.

>>> import gymnasium, aqf.eval.gym_env  # the import registers the id
>>> env = gymnasium.make("aqf/ObjectNav-v0", scenario="fridge_far_target", domain="shifted", seed=500)
>>> obs, info = env.reset()
>>> obs, reward, terminated, truncated, info = env.step({"trajectory": traj, "stop": 0})

One environment plays the episodes the closed-loop runner (:func:`aqf.eval.closed_loop.run_closed_loop`)
plays for the same scenario, domain and seed: the same start poses, task texts, frames (sensor noise
per step), controller and caps. ``reset()`` moves to the next episode of that list (``options=
{"episode": i}`` picks one; ``reset(seed=s)`` reseeds ``np_random`` and starts the list again).

* **Observation**: ``{"rgb": uint8 (H, W, 3), "task": str}``; in ``mode="given"`` also
  ``"instruction"`` (the oracle's); with ``privileged=True`` also ``"pose"`` (x, y, yaw) and
  ``"distance_to_goal"`` (geodesic metres), and ``info["oracle"]`` holds the oracle's label as
  plain data (instruction, direction, expert trajectory and mask, visible objects); the label
  object the scripted agents read is :attr:`ObjectNavEnv.oracle_label`.
* **Action**: ``{"trajectory": float64 (H, 4) local-frame waypoints (x, y, cos yaw, sin yaw),
  "stop": 0 | 1}``. Stop ends the episode (success if within the success distance of a goal view
  point); otherwise the controller executes the first ``execute_steps`` waypoints.
* **Reward** (Habitat's ObjectNav PPO convention): the decrease of the geodesic distance to the goal,
  a slack of -0.01 per step, and +2.5 for a successful stop.
* **Info**: ``success``, ``spl``, ``distance_to_goal``, ``collisions``, ``control_steps``,
  ``sim_time_s``, ``called_stop``, ``end_reason``, ``episode_id``, ``scenario`` and ``sample_seed``
  (the seed the runner gives a policy at this step).

A malformed action (wrong shape, NaN, a stop flag other than 0/1) raises ``ValueError`` and leaves
the episode as it was.
"""

from __future__ import annotations

import string
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from aqf.eval.closed_loop import episode_task, sample_seed, step_rng, stop_rule
from aqf.eval.oracle import Oracle
from aqf.model.decision import Decision, Observation
from aqf.sim.robot import Pose
from aqf.sim.world import spl

ENV_ID = "aqf/ObjectNav-v0"
SLACK_REWARD = -0.01
SUCCESS_REWARD = 2.5
TEXT_CHARSET = string.ascii_letters + string.digits + " ,.'-?!"
TEXT_MAX = 256
# bounds of a waypoint's position: far beyond what the robot covers in one chunk (keeps sampled
# random actions finite, as check_env draws them)
WAYPOINT_BOUND_M = 10.0
POSITION_BOUND_M = 1000.0  # of privileged poses and distances (apartments span tens of metres)


def register_envs() -> None:
    """Registers ``aqf/ObjectNav-v0`` with Gymnasium (idempotent; run on import of this module)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="aqf.eval.gym_env:ObjectNavEnv", disable_env_checker=False)


class ObjectNavEnv(gym.Env):
    """One scenario's ObjectNav episodes (see the module docstring).

    Args:
        scenario: a name of :mod:`aqf.sim.scenarios` (e.g. ``fridge_far_target``).
        domain: ``train`` or ``shifted``.
        seed: the episode generator's seed and the run seed of frames and oracle (the runner's
            ``eval.closed_loop.episode_seed`` and ``seed`` when both are equal).
        episodes: how many episodes the list holds.
        mode: ``generated`` (the agent makes its own instruction) or ``given`` (the oracle's
            instruction is in the observation).
        privileged: add pose, distance to goal and the oracle label (for scripted agents).
        preset / overrides / config: the settings (simulator, labeler, caps); ``config`` wins.
    """

    # one frame per control step: execute_steps (4) waypoints of waypoint_dt (0.5 s) at the defaults
    metadata = {"render_modes": ["rgb_array"], "render_fps": 0.5}

    def __init__(
        self,
        scenario: str = "fridge_far_target",
        domain: str = "shifted",
        seed: int = 0,
        episodes: int = 8,
        mode: str = "generated",
        privileged: bool = False,
        preset: str = "tiny",
        overrides: list[str] | None = None,
        config=None,
        render_mode: str | None = None,
    ) -> None:
        from aqf.config import load_config
        from aqf.sim.scenarios import generate_episodes

        if mode not in ("generated", "given"):
            raise ValueError(f"mode must be 'generated' or 'given', got {mode!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if int(episodes) < 1:
            raise ValueError(f"episodes must be >= 1, got {episodes}")
        self.cfg = config if config is not None else load_config(preset, list(overrides or []))
        self.scenario, self.domain, self.seed_value = scenario, domain, int(seed)
        self.mode, self.privileged, self.render_mode = mode, bool(privileged), render_mode
        self.cc = self.cfg.eval.closed_loop
        self.horizon = int(self.cfg.policy.head.horizon)
        self.episodes, self.worlds, self.generation = generate_episodes(
            scenario, domain, int(episodes), self.seed_value, self.cfg.sim
        )
        self.oracle = Oracle(self.cfg.sim, self.cfg.data)
        cam = self.cfg.sim.camera
        text = spaces.Text(TEXT_MAX, charset=TEXT_CHARSET)
        obs = {"rgb": spaces.Box(0, 255, (cam.height, cam.width, 3), np.uint8), "task": text}
        if mode == "given":
            obs["instruction"] = text
        if self.privileged:
            big = POSITION_BOUND_M
            obs["pose"] = spaces.Box(np.array([-big, -big, -np.pi]), np.array([big, big, np.pi]), dtype=np.float64)
            obs["distance_to_goal"] = spaces.Box(0.0, big, (1,), np.float64)
        self.observation_space = spaces.Dict(obs)
        lo = np.tile([-WAYPOINT_BOUND_M, -WAYPOINT_BOUND_M, -1.0, -1.0], (self.horizon, 1))
        # float64, as the controller executes it (a policy's trajectory passes unrounded)
        self.action_space = spaces.Dict(
            {"trajectory": spaces.Box(lo, -lo, dtype=np.float64), "stop": spaces.Discrete(2)}
        )
        self._next_episode = 0
        self._ep = None

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._next_episode = 0
        options = dict(options or {})
        index = options.pop("episode", None)
        if options:
            raise ValueError(f"unknown reset options {sorted(options)} (known: 'episode')")
        if index is None:
            index = self._next_episode
        index = int(index)
        if not 0 <= index < len(self.episodes):
            raise ValueError(f"episode index {index} outside [0, {len(self.episodes)})")
        self._next_episode = (index + 1) % len(self.episodes)
        ep = self.episodes[index]
        self._ep, self._index, self._world = ep, index, self.worlds[ep.scene_id]
        self._robot = self._world.make_robot(Pose(*ep.start))
        self._task = episode_task(ep, self.seed_value)
        self._step, self._sim_time, self._done = 0, 0.0, False
        self._called_stop, self._end_reason = False, None
        self._distance = self._goal_distance()
        self._observe()
        return self._obs, self._info()

    def step(self, action):
        if self._ep is None:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the episode has ended: call reset()")
        traj, stop = self._check_action(action)
        reward = SLACK_REWARD
        self._step += 1
        if stop:
            self._called_stop, self._end_reason, self._done = True, "stop", True
            success = self._success()
            reward += SUCCESS_REWARD if success else 0.0
            return self._obs, reward, True, False, self._info()
        res = self._world.controller.execute(self._robot, traj, self.cc.execute_steps)
        self._sim_time += res.sim_steps * self.cfg.sim.robot.sim_dt
        before, self._distance = self._distance, self._goal_distance()
        if np.isfinite(before) and np.isfinite(self._distance):
            reward += before - self._distance
        truncated = False
        if self._step >= self.cc.max_control_steps:
            truncated, self._end_reason = True, "step_cap"
        elif self._sim_time >= self.cc.max_episode_s:
            truncated, self._end_reason = True, "time_cap"
        self._done = truncated
        self._observe()
        return self._obs, float(reward), False, truncated, self._info()

    def render(self):
        return None if self.render_mode is None or self._ep is None else self._obs["rgb"].copy()

    def close(self) -> None:
        for w in {id(w): w for w in getattr(self, "worlds", {}).values()}.values():
            w.close()

    # ------------------------------------------------------------------ internals
    def _check_action(self, action) -> tuple[np.ndarray, bool]:
        if not isinstance(action, dict) or set(action) != {"trajectory", "stop"}:
            got = sorted(action) if isinstance(action, dict) else type(action).__name__
            raise ValueError(f"action must be a dict with keys 'trajectory' and 'stop', got {got}")
        traj = np.asarray(action["trajectory"], dtype=np.float64)
        if traj.shape != (self.horizon, 4):
            raise ValueError(f"action['trajectory'] must have shape ({self.horizon}, 4), got {traj.shape}")
        if not np.isfinite(traj).all():
            raise ValueError("action['trajectory'] contains NaN or inf")
        stop = np.asarray(action["stop"])
        if stop.shape != () or stop.item() not in (0, 1):
            raise ValueError(f"action['stop'] must be 0 or 1, got {action['stop']!r}")
        return traj, bool(stop.item())

    def _goal_distance(self) -> float:
        return float(self._world.distance_to_goal(self._ep.object_category, self._robot.pose.xy))

    def _success(self) -> bool:
        return bool(self._called_stop and self._world.is_success(self._ep.object_category, self._robot.pose.xy))

    def _observe(self) -> None:
        p = Pose(*self._robot.pose.as_array())
        seed, ep, k = self.seed_value, self._ep, self._step
        rgb = self._world.renderer(seed=seed).rgb(p.x, p.y, p.yaw, rng=step_rng(seed, ep, k, 2))
        self._label = None
        if self.mode == "given" or self.privileged:
            self._label = self.oracle.label(
                self._world, p, ep.object_category, self._task, ep.geodesic_distance, step_rng(seed, ep, k, 3)
            )
        obs = {"rgb": rgb, "task": self._task}
        if self.mode == "given":
            # no reachable goal view point from here: the oracle's answer is to stop
            obs["instruction"] = self._label.text if self._label is not None else "stop"
        if self.privileged:
            obs["pose"] = np.array([p.x, p.y, np.arctan2(np.sin(p.yaw), np.cos(p.yaw))], dtype=np.float64)
            # no reachable goal view point: the bound stands for "infinitely far"
            d = min(self._distance, POSITION_BOUND_M)
            obs["distance_to_goal"] = np.array([d], dtype=np.float64)
        self._obs = obs

    def _info(self) -> dict:
        ep, success = self._ep, self._success()
        info = {
            "episode_id": ep.episode_id,
            "episode_index": self._index,
            "scenario": ep.scenario,
            "success": success,
            "spl": spl(success, ep.geodesic_distance, float(self._robot.path_length)),
            "distance_to_goal": self._distance,
            "collisions": int(self._robot.collisions),
            "control_steps": self._step,
            "sim_time_s": round(self._sim_time, 3),
            "called_stop": self._called_stop,
            "end_reason": self._end_reason,
            "sample_seed": sample_seed(self.seed_value, ep, self._step),
        }
        if self.privileged:
            lab = self._label
            info["oracle"] = (
                None
                if lab is None
                else {
                    "instruction": lab.text,
                    "direction": lab.direction,
                    "trajectory": np.asarray(lab.chunk.actions, dtype=np.float64),
                    "mask": np.asarray(lab.chunk.mask, dtype=bool),
                    "visible": [v.as_dict() for v in lab.visible],
                }
            )
        return info

    @property
    def oracle_label(self):
        """The :class:`~aqf.eval.oracle.OracleLabel` of the current state (``privileged`` or ``given``
        mode; None otherwise or when no goal view point is reachable): what the runner's scripted
        agents read. ``info["oracle"]`` carries the same as plain data."""
        return self._label


def agent_observation(obs: dict, info: dict, oracle=None) -> Observation:
    """What an :class:`aqf.model.decision.Agent` gets from one environment step: the runner's
    observation, with the step's sampling seed, the given instruction and ``oracle`` (the
    environment's :attr:`ObjectNavEnv.oracle_label`, for the scripted agents)."""
    return Observation(obs["rgb"], obs["task"], int(info["sample_seed"]), obs.get("instruction"), oracle)


def decision_action(d: Decision, cfg) -> dict:
    """The environment action of an agent's decision under the runner's stop rules (an instruction
    whose longest parsing prefix is ``stop``, or a still trajectory with ``stop_on_still``)."""
    rule = stop_rule(d, cfg.data.motion, cfg.data.labeler.horizon_steps, cfg.eval.closed_loop.stop_on_still)
    return {"trajectory": np.asarray(d.trajectory, dtype=np.float64), "stop": int(rule is not None)}


register_envs()
