"""The Gymnasium environment ``aqf/ObjectNav-v0``: Gymnasium's own checker, the same episodes as the
closed-loop runner for scripted agents (oracle, random), vectorisation, and malformed actions."""

import dataclasses

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from aqf.config import load_config
from aqf.eval.agents import OracleAgent, RandomAgent
from aqf.eval.closed_loop import run_closed_loop
from aqf.eval.gym_env import ENV_ID, ObjectNavEnv, agent_observation, decision_action
from aqf.sim.scenarios import generate_episodes

SEED = 500
SCENARIOS = ("fridge_far_target", "door_obstacle", "chair_turn_around", "table_sharp_turn")
# the outcome of an episode both ways; path length and final distance rounded as the runner's trail
KEYS = ("episode_id", "success", "called_stop", "stop_rule_called", "control_steps", "collisions", "end_reason")


@pytest.fixture(scope="module")
def cfg():
    c = load_config("tiny", ["sim.camera.width=64", "sim.camera.height=64"])
    c.eval.closed_loop = dataclasses.replace(c.eval.closed_loop, max_control_steps=12)
    return c


def _make(cfg, scenario, episodes=2, seed=SEED, **kw):
    return ObjectNavEnv(scenario=scenario, domain="shifted", seed=seed, episodes=episodes, config=cfg, **kw)


def _run_env(env: ObjectNavEnv, agent, cfg) -> list[dict]:
    out = []
    for _ in range(len(env.episodes)):
        obs, info = env.reset()
        done = False
        while not done:
            d = agent.act([agent_observation(obs, info, env.oracle_label)])[0]
            obs, _, terminated, truncated, info = env.step(decision_action(d, cfg))
            done = terminated or truncated
        out.append(
            {
                "episode_id": info["episode_id"],
                "success": info["success"],
                "called_stop": info["called_stop"],
                "stop_rule_called": info["called_stop"],
                "control_steps": info["control_steps"],
                "collisions": info["collisions"],
                "end_reason": info["end_reason"],
                "spl": round(info["spl"], 6),
                "distance_to_goal": round(info["distance_to_goal"], 6),
            }
        )
    return out


def _run_runner(cfg, scenario, agent, episodes=2) -> list[dict]:
    eps, worlds, _ = generate_episodes(scenario, "shifted", episodes, SEED, cfg.sim)
    try:
        res = run_closed_loop(agent, eps, worlds, cfg.sim, cfg.data, cfg.eval.closed_loop, "generated", seed=SEED)
    finally:
        for w in worlds.values():
            w.close()
    return [
        {
            "episode_id": e["episode_id"],
            "success": e["success"],
            "called_stop": e["called_stop"],
            "stop_rule_called": e["stop_rule"] is not None,
            "control_steps": e["control_steps"],
            "collisions": e["collisions"],
            "end_reason": e["end_reason"],
            "spl": round(e["spl"], 6),
            "distance_to_goal": round(e["distance_to_goal"], 6),
        }
        for e in sorted(res.episodes, key=lambda e: e["index"])
    ]


def test_gymnasium_env_checker_passes_and_make_registers_the_id(cfg):
    env = gymnasium.make(ENV_ID, scenario="fridge_far_target", domain="shifted", seed=3, episodes=2, config=cfg)
    try:
        check_env(env.unwrapped)
        obs, info = env.reset(seed=11)
        assert obs["rgb"].shape == (64, 64, 3) and obs["rgb"].dtype == np.uint8 and "fridge" in obs["task"]
        assert set(obs) == {"rgb", "task"} and "oracle" not in info  # nothing privileged by default
        assert env.observation_space.contains(obs)
        obs2, info2 = env.reset(seed=11)  # a seeded reset restarts the episode list
        assert info2["episode_id"] == info["episode_id"] and np.array_equal(obs2["rgb"], obs["rgb"])
    finally:
        env.close()
    priv = _make(cfg, "door_obstacle", privileged=True, mode="given")
    try:
        check_env(priv)
        obs, info = priv.reset(options={"episode": 1})
        assert info["episode_index"] == 1 and obs["instruction"] == info["oracle"]["instruction"]
        assert obs["distance_to_goal"][0] == pytest.approx(info["distance_to_goal"])
        assert info["oracle"]["trajectory"].shape == (cfg.policy.head.horizon, 4)
    finally:
        priv.close()


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_oracle_and_random_agents_give_the_runners_outcomes(cfg, scenario):
    for agent in (OracleAgent(), RandomAgent(stop_prob=0.1)):
        env = _make(cfg, scenario, privileged=True)
        try:
            got = _run_env(env, agent, cfg)
        finally:
            env.close()
        want = _run_runner(cfg, scenario, agent)
        assert got == want, f"{agent.name} on {scenario}"
    assert all(e["success"] for e in _run_runner(cfg, scenario, OracleAgent()))


def test_vector_env_keeps_each_envs_results(cfg):
    agent = RandomAgent(stop_prob=0.1)
    seeds = (SEED, SEED + 1)
    single = []
    for s in seeds:
        env = _make(cfg, "chair_turn_around", episodes=1, seed=s)
        try:
            obs, info = env.reset()
            trace = []
            while True:
                d = agent.act([agent_observation(obs, info)])[0]
                obs, r, te, tr, info = env.step(decision_action(d, cfg))
                trace.append((round(float(r), 6), te, tr, info["control_steps"]))
                if te or tr:
                    break
            single.append(trace)
        finally:
            env.close()
    vec = gymnasium.vector.SyncVectorEnv(
        [lambda s=s: _make(cfg, "chair_turn_around", episodes=1, seed=s) for s in seeds],
        autoreset_mode=gymnasium.vector.AutoresetMode.SAME_STEP,
    )
    try:
        obs, info = vec.reset()
        traces: list[list] = [[], []]
        live = [True, True]
        while any(live):
            acts = [
                decision_action(
                    agent.act(
                        [
                            agent_observation(
                                {"rgb": obs["rgb"][i], "task": obs["task"][i]}, {"sample_seed": info["sample_seed"][i]}
                            )
                        ]
                    )[0],
                    cfg,
                )
                for i in range(2)
            ]
            action = {
                "trajectory": np.stack([a["trajectory"] for a in acts]),
                "stop": np.array([a["stop"] for a in acts]),
            }
            obs, r, te, tr, info = vec.step(action)
            for i in range(2):
                if live[i]:
                    steps = info["final_info"]["control_steps"][i] if (te[i] or tr[i]) else info["control_steps"][i]
                    traces[i].append((round(float(r[i]), 6), bool(te[i]), bool(tr[i]), int(steps)))
                    live[i] = not (te[i] or tr[i])
    finally:
        vec.close()
    assert traces == single


def test_malformed_actions_raise_and_leave_the_episode_unchanged(cfg):
    env = _make(cfg, "fridge_far_target", episodes=1)
    try:
        obs, info = env.reset()
        h = cfg.policy.head.horizon
        good = {"trajectory": np.tile([0.2, 0.0, 1.0, 0.0], (h, 1)), "stop": 0}
        nan = np.tile([0.2, 0.0, 1.0, 0.0], (h, 1))
        nan[2, 0] = np.nan
        bad = [
            ({"trajectory": np.zeros((h + 1, 4)), "stop": 0}, "shape"),
            ({"trajectory": nan, "stop": 0}, "NaN"),
            ({"trajectory": good["trajectory"], "stop": 2}, "0 or 1"),
            ({"trajectory": good["trajectory"]}, "keys"),
            (good["trajectory"], "dict"),
        ]
        pose = env._robot.pose.as_array().copy()
        for action, msg in bad:
            with pytest.raises(ValueError, match=msg):
                env.step(action)
        assert np.array_equal(env._robot.pose.as_array(), pose)
        obs2, _, _, _, info2 = env.step(good)
        assert info2["control_steps"] == 1 and not np.array_equal(env._robot.pose.as_array(), pose)
        with pytest.raises(ValueError, match="episode index"):
            env.reset(options={"episode": 5})
        with pytest.raises(ValueError, match="unknown reset options"):
            env.reset(options={"scene": 1})
    finally:
        env.close()
    with pytest.raises(ValueError, match="mode"):
        _make(cfg, "fridge_far_target", mode="teleop")
