"""The closed-loop runner with scripted agents (oracle, always-turn-left), determinism of the
per-step logs with a real (untrained) policy, crashed environments, and the probe runner."""

import dataclasses
import warnings

import numpy as np
import pytest

from aqf.config import load_config
from aqf.eval.agents import ConstantAgent, OracleAgent
from aqf.eval.closed_loop import run_closed_loop
from aqf.eval.metrics import scenario_metrics
from aqf.eval.probes import probe_metrics, run_probes
from aqf.model.agent import PolicyAgent
from aqf.sim.scenarios import CLOSED_LOOP_SCENARIOS, generate_episodes
from small import SMALL_MODEL


@pytest.fixture(scope="module")
def cfg():
    return load_config("tiny", ["sim.camera.width=64", "sim.camera.height=64"])


@pytest.fixture(scope="module")
def suite(cfg):
    """Three shifted-domain episodes of each closed-loop scenario with their worlds."""
    eps, worlds = [], {}
    for sc in CLOSED_LOOP_SCENARIOS:
        e, w, _ = generate_episodes(sc, "shifted", 3, 500, cfg.sim)
        eps += e
        worlds.update(w)
    yield eps, worlds
    for w in worlds.values():
        w.close()


def test_oracle_policy_succeeds_without_ood_and_follows_directions(cfg, suite):
    eps, worlds = suite
    res = run_closed_loop(OracleAgent(), eps, worlds, cfg.sim, cfg.data, cfg.eval.closed_loop, "generated", seed=0)
    m = scenario_metrics(res.episodes, res.steps)
    assert m["episodes"] == len(eps) == 12 and m["failed"] == 0
    assert m["success"]["value"] == 1.0  # stop is said at the goal, never short of it
    assert m["stopped_by"] == {"instruction": 12, "still": 0}
    assert m["instruction_ood"]["k"] == 0
    assert m["instruction_direction"]["value"] == 1.0
    assert m["action_direction"]["value"] >= 0.95
    assert m["collisions"]["total"] <= 2
    assert all(s["instruction"] == s["oracle_instruction"] for s in res.steps)
    stops = [e for e in res.episodes if e["end_reason"] == "stop"]
    assert len(stops) == 12 and all(e["spl"] > 0.5 for e in res.episodes if e["success"])
    assert all(e["stop_rule"] == "instruction" for e in stops) and all(e["agent"] == "oracle" for e in res.episodes)


def test_always_turn_left_gets_the_expected_direction_scores(cfg, suite):
    eps, worlds = suite
    cc = dataclasses.replace(cfg.eval.closed_loop, max_control_steps=6)
    res = run_closed_loop(ConstantAgent("turn left"), eps[::3], worlds, cfg.sim, cfg.data, cc, "generated", seed=0)
    m = scenario_metrics(res.episodes, res.steps)
    left = sum(s["oracle_direction"] == "left" for s in res.steps)
    assert m["instruction_direction"]["k"] == left and m["instruction_direction"]["n"] == len(res.steps) == 4 * 6
    assert m["action_direction"]["value"] == 1.0  # it does turn left, as it says
    assert m["instruction_ood"]["k"] == 0 and m["success"]["k"] == 0
    assert all(e["end_reason"] == "step_cap" for e in res.episodes)


def test_an_unscored_run_skips_the_oracle_and_moves_the_same(cfg, suite):
    from aqf.eval.configuration_eval import ClosedLoopConfig

    eps, worlds = suite
    cc = dataclasses.replace(cfg.eval.closed_loop, max_control_steps=3)
    scored = run_closed_loop(ConstantAgent("turn left"), eps[:2], worlds, cfg.sim, cfg.data, cc, "generated", seed=0)
    bare = run_closed_loop(
        ConstantAgent("turn left"),
        eps[:2],
        worlds,
        cfg.sim,
        cfg.data,
        dataclasses.replace(cc, score=False),
        "generated",
        seed=0,
    )
    assert "oracle" in scored.timings and "oracle" not in bare.timings
    assert all(s["oracle_direction"] is None and s["instruction_direction_correct"] is None for s in bare.steps)
    assert [s["pose"] for s in bare.steps] == [s["pose"] for s in scored.steps]
    assert [e["distance_to_goal"] for e in bare.episodes] == [e["distance_to_goal"] for e in scored.episodes]
    with pytest.raises(Exception, match="score=false needs instructions=generated"):
        ClosedLoopConfig(score=False, instructions="given")


def test_given_mode_feeds_the_oracle_instruction(cfg, suite):
    eps, worlds = suite
    cc = dataclasses.replace(cfg.eval.closed_loop, max_control_steps=3)
    res = run_closed_loop(ConstantAgent("turn left"), eps[:2], worlds, cfg.sim, cfg.data, cc, "given", seed=0)
    assert res.steps and all(s["instruction"] == s["oracle_instruction"] and not s["generated"] for s in res.steps)
    m = scenario_metrics(res.episodes, res.steps)
    assert m["instruction_ood"]["n"] == 0 and m["instruction_direction"]["n"] == 0


class _NaNAgent(ConstantAgent):
    """Returns a NaN trajectory for observations whose task names a chair."""

    def act(self, observations):
        out = super().act(observations)
        for o, d in zip(observations, out):
            if "chair" in o.task:
                d.samples = np.full_like(d.samples, np.nan)
        return out


def test_a_crashed_environment_fails_its_episode_and_the_run_goes_on(cfg, suite):
    eps, worlds = suite
    cc = dataclasses.replace(cfg.eval.closed_loop, max_control_steps=2)
    inside = eps[0]
    obj = worlds[inside.scene_id].scene.objects[inside.closest_goal_object_id]
    bad_start = dataclasses.replace(
        inside, episode_id=inside.episode_id + "-bad", start=(float(obj.center[0]), float(obj.center[1]), 0.0)
    )
    chosen = [bad_start, eps[1], eps[6], eps[9]]  # eps[6:9] are chair episodes
    res = run_closed_loop(_NaNAgent(), chosen, worlds, cfg.sim, cfg.data, cc, "generated", seed=0)
    by_id = {e["episode_id"]: e for e in res.episodes}
    assert len(by_id) == 4
    assert by_id[bad_start.episode_id]["failed"] and "overlaps an obstacle" in by_id[bad_start.episode_id]["failure"]
    assert by_id[eps[6].episode_id]["failed"] and "NaN" in by_id[eps[6].episode_id]["failure"]
    assert not by_id[eps[1].episode_id]["failed"] and by_id[eps[1].episode_id]["control_steps"] == 2
    assert scenario_metrics(res.episodes, res.steps)["failed"] == 2


@pytest.fixture(scope="module")
def small_policy():
    from aqf.model.modeling_vla import NavVLA

    c = load_config("tiny", SMALL_MODEL)
    return NavVLA.from_config(c.policy, c.backbone, c.train.policy.routing, c.seed).eval(), c


def _strip(steps):
    return [{k: v for k, v in s.items() if k != "timings_ms"} for s in steps]


def test_same_seed_gives_identical_per_step_logs(small_policy, suite):
    model, c = small_policy
    eps, worlds = suite
    cc = dataclasses.replace(c.eval.closed_loop, max_control_steps=2, max_new_tokens=6, envs=2)
    agent = PolicyAgent(model, "small", num_samples=3, max_new_tokens=6)
    runs = [run_closed_loop(agent, eps[:3], worlds, c.sim, c.data, cc, "generated", seed=s) for s in (7, 7, 8)]
    a, b, other = (_strip(r.steps) for r in runs)
    assert len(a) == 6 and a == b
    assert [s["samples"] for s in a] != [s["samples"] for s in other]
    for s in a:
        assert np.asarray(s["samples"]).shape == (3, 8, 4) and 0 <= s["chosen"] < 3
        assert isinstance(s["ood"], bool) and "timings_ms" in runs[0].steps[0]
    t = runs[0].timings
    for stage in (
        "render",
        "oracle",
        "vision_encoder",
        "lm_prefill",
        "instruction_generation",
        "parse_pack",
        "interface",
        "diffusion_sampling",
        "simulator",
    ):
        assert t[stage] > 0, stage
    # the batch composition does not change an environment's samples
    c1 = run_closed_loop(agent, eps[:1], worlds, c.sim, c.data, dataclasses.replace(cc, envs=1), "generated", seed=7)
    assert np.allclose(c1.steps[0]["samples"], a[0]["samples"], atol=2e-3)


def test_probe_runner_scores_a_scripted_agent(cfg):
    pc = dataclasses.replace(cfg.eval.probes, scene_seeds=[0], views=2, domains=["train", "shifted"])
    res = run_probes(ConstantAgent("turn left", num_samples=4), cfg.sim, cfg.data.motion, pc)
    m = probe_metrics(res.samples)
    d = m["families"]["directional_control"]
    assert d["samples"] == 2 * 2 * 4 * 4  # domains x views x instructions x samples
    assert d["correctness"]["value"] == 0.5  # right for the two left instructions only
    assert m["families"]["motion_templates"]["correctness"]["k"] == 0  # a left arc is no forward traversal
    assert set(d["by_domain"]) == {"train", "shifted"}
    assert 0 < m["overall"]["quality"]["value"] < 1
    assert len(res.items) == sum(f["pairs"] for f in m["families"].values())


def test_probe_renderer_gives_each_item_its_own_reproducible_frame(cfg):
    from aqf.eval.probes import ProbeRenderer, probe_items

    pc = dataclasses.replace(cfg.eval.probes, scene_seeds=[0], views=2, domains=["shifted"])
    its = [it for it in probe_items(pc, cfg.sim.robot.radius, cfg.data.motion) if it.family == "object_grounding"]
    a, b = its[0], its[1]  # one scene and view, two named objects: the same pose, other keys
    assert a.scene.visual.noise_std > 0  # the shifted domain's sensor noise, drawn per item
    with ProbeRenderer(cfg.sim, seed=0) as r0, ProbeRenderer(cfg.sim, seed=0) as again:
        fa = r0.frame(a)
        assert fa.shape == (cfg.sim.camera.height, cfg.sim.camera.width, 3) and fa.dtype == np.uint8
        assert np.array_equal(fa, again.frame(a))  # same seed and item: the same frame
        given, generated = r0.observation(a), r0.observation(a, given_instruction=False)
        assert given.instruction == a.instruction and generated.instruction is None
        assert given.seed == generated.seed and given.task == a.task
        assert r0.observation(b).seed != given.seed  # the sampling seed follows the item
    with ProbeRenderer(cfg.sim, seed=1) as r1:
        assert not np.array_equal(fa, r1.frame(a))  # the render noise follows the seed


# --------------------------------------------------------------------------- stop rules and baselines
def _decision(text, traj):
    from aqf.data.grammar import parse
    from aqf.eval.agents import Decision

    return Decision(text, True, parse(text) is None, parse(text), np.asarray(traj, float)[None], 0)


def test_stop_rules_prefix_and_still():
    from aqf.data.semantics import MotionThresholds
    from aqf.eval.agents import unicycle_chunk
    from aqf.eval.closed_loop import stop_rule

    th = MotionThresholds()
    still = np.tile([0.01, 0.0, 1.0, 0.0], (8, 1))
    moving = unicycle_chunk(0.4, 0.0)
    assert stop_rule(_decision("stop", moving), th, 4, True) == "instruction"
    assert stop_rule(_decision("stop stop turn", moving), th, 4, True) == "instruction"  # garbled, stop prefix
    assert stop_rule(_decision("turn left", still), th, 4, True) == "still"
    assert stop_rule(_decision("turn left", still), th, 4, False) is None
    assert stop_rule(_decision("turn left", moving), th, 4, True) is None
    # only the label horizon counts: still for 2 s, then moving away
    late = np.vstack([np.tile([0.0, 0.0, 1.0, 0.0], (4, 1)), unicycle_chunk(0.5, 0.0)[:4]])
    assert stop_rule(_decision("move forward", late), th, 4, True) == "still"
    assert stop_rule(_decision("move forward", late), th, None, True) is None


def test_still_trajectory_stops_an_episode_and_the_logs_say_so(cfg, suite):
    eps, worlds = suite
    agent = ConstantAgent("move forward", np.tile([0.0, 0.0, 1.0, 0.0], (8, 1)))
    res = run_closed_loop(agent, eps[::3], worlds, cfg.sim, cfg.data, cfg.eval.closed_loop, "generated", seed=0)
    assert all(
        e["end_reason"] == "stop" and e["stop_rule"] == "still" and e["control_steps"] == 1 for e in res.episodes
    )
    assert [s["stop_rule"] for s in res.steps] == ["still"] * 4
    cc = dataclasses.replace(cfg.eval.closed_loop, stop_on_still=False, max_control_steps=2)
    res = run_closed_loop(agent, eps[::3], worlds, cfg.sim, cfg.data, cc, "generated", seed=0)
    assert all(e["end_reason"] == "step_cap" and e["stop_rule"] is None for e in res.episodes)


def test_visible_goal_rule_turns_towards_a_seen_goal_and_stops_next_to_it():
    from aqf.data.grammar import DirectionContext
    from aqf.data.landmarks import VisibleObject
    from aqf.data.semantics import motion_semantics
    from aqf.eval.agents import Observation, VisibleGoalAgent
    from aqf.eval.oracle import OracleLabel

    def obs(visible):
        lab = OracleLabel("x", None, "left", None, visible, DirectionContext())
        return Observation(np.zeros((8, 8, 3), np.uint8), "find the fridge", 0, None, lab)

    fridge = lambda b, d: VisibleObject(3, "fridge", "white", (0, 0, 1, 1), 400, d, np.radians(b))  # noqa: E731
    agent = VisibleGoalAgent()
    left, right, ahead, near = agent.act(
        [obs([fridge(30, 3.0)]), obs([fridge(-30, 3.0)]), obs([fridge(2, 3.0)]), obs([fridge(30, 0.5)])]
    )
    assert left.instruction == "move towards the fridge" and motion_semantics(left.trajectory).direction == "left"
    assert motion_semantics(right.trajectory).direction == "right"
    assert motion_semantics(ahead.trajectory).direction == "straight"
    assert near.instruction == "stop"
    none, chair = agent.act([obs([]), obs([VisibleObject(1, "chair", "red", (0, 0, 1, 1), 400, 2.0, 0.5)])])
    assert none.instruction == chair.instruction == "move forward"


def test_baselines_bracket_the_closed_loop_tables(tmp_path):
    from aqf.eval.evaluate import evaluate_baselines
    from aqf.eval.tables import closed_loop_tables

    over = [
        "sim.camera.width=64",
        "sim.camera.height=64",
        "eval.closed_loop.scenarios=[fridge_far_target]",
        "eval.closed_loop.episodes=3",
        "eval.closed_loop.max_control_steps=12",
    ]
    res = evaluate_baselines(tmp_path / "bl", "tiny", over, ["given"], show_progress=False)
    base = res["baselines"]
    assert set(base) == {"oracle", "always turn left", "visible-goal rule"}
    assert base["oracle"]["given"]["fridge_far_target"]["success"]["value"] == 1.0
    assert base["always turn left"]["given"]["fridge_far_target"]["success"]["k"] == 0
    table = closed_loop_tables([res])["percent"]
    rows = [r for r in table.splitlines() if "Fridge" in r]
    assert [r.split("|")[1].strip() for r in rows] == [
        "Baseline: oracle",
        "Baseline: always turn left",
        "Baseline: visible-goal rule",
    ]
    again = evaluate_baselines(tmp_path / "bl", "tiny", over, ["given"], show_progress=False)  # resumes: no rerun
    import json

    assert json.dumps(again["baselines"], sort_keys=True) == json.dumps(base, sort_keys=True)  # NaN-safe


def test_baselines_cli_refuses_a_bad_scenario(tmp_path, capsys):
    from aqf.cli import main

    assert main(["eval", "baselines", "--out", str(tmp_path / "b"), "--scenarios", "fridge_far", "--no-progress"]) == 2
    assert "unknown scenario 'fridge_far'" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()


def test_compiled_single_observation_path_matches_eager_and_falls_back(small_policy, suite, monkeypatch):
    import torch

    from aqf.eval.agents import Observation

    model, c = small_policy
    eps, worlds = suite
    rgb = worlds[eps[0].scene_id].renderer(seed=0).rgb(*eps[0].start, rng=np.random.default_rng(0))
    obs = [Observation(rgb, "find the chair", 3, "turn left")]
    eager = PolicyAgent(model, "eager", num_samples=3).act(obs)[0]
    compiled = PolicyAgent(model, "compiled", num_samples=3, compile=True)
    got = compiled.act(obs)[0]
    assert compiled._compiled is not None and compiled.compile  # the compiled pair was used
    np.testing.assert_allclose(got.samples, eager.samples, atol=1e-4)
    assert got.chosen == eager.chosen
    two = PolicyAgent(model, "batched", num_samples=3, compile=True)
    two.act(obs * 2)
    assert two._compiled is None  # batches stay eager

    def broken(*_, **__):
        return lambda *a, **k: (_ for _ in ()).throw(RuntimeError("no C++ compiler"))

    monkeypatch.setattr(torch, "compile", broken)
    fallback = PolicyAgent(model, "fallback", num_samples=3, compile=True)
    with pytest.warns(RuntimeWarning, match="no C\\+\\+ compiler"):
        d = fallback.act(obs)[0]
    assert not fallback.compile
    np.testing.assert_allclose(d.samples, eager.samples, atol=1e-6)


def test_compiled_generation_runs_the_fixed_grid_vision_tower_and_matches_eager(small_policy, suite, monkeypatch):
    """One robot's generated-instruction step: the compiled fixed-grid vision tower gives the same
    instruction, pack and samples as the eager loop; a failed compilation falls back to the same
    encoder, eager, with a warning that names the vision tower."""
    import torch

    from aqf.eval.agents import Observation

    model, c = small_policy
    eps, worlds = suite
    rgb = worlds[eps[0].scene_id].renderer(seed=0).rgb(*eps[0].start, rng=np.random.default_rng(0))
    obs = [Observation(rgb, "find the chair", 5, None)]
    eager = PolicyAgent(model, "eager", num_samples=3, max_new_tokens=6).act(obs)[0]
    agent = PolicyAgent(model, "compiled", num_samples=3, max_new_tokens=6, compile=True)
    got = agent.act(obs)[0]
    ((compiled, _),) = agent._vision_encoders.values()  # one grid, compiled, still in use
    assert compiled is not None and agent.compile
    assert got.generated and got.instruction == eager.instruction and got.ood == eager.ood
    np.testing.assert_allclose(got.samples, eager.samples, atol=1e-4)
    assert got.timings["vision_encoder"] > 0.0  # still timed as its own stage

    def broken(*_, **__):
        return lambda *a, **k: (_ for _ in ()).throw(RuntimeError("no C++ compiler"))

    monkeypatch.setattr(torch, "compile", broken)
    fallback = PolicyAgent(model, "fallback", num_samples=3, max_new_tokens=6, compile=True)
    with pytest.warns(RuntimeWarning, match="vision tower failed"):
        d = fallback.act(obs)[0]
    assert [enc[0] for enc in fallback._vision_encoders.values()] == [None]
    assert d.instruction == eager.instruction
    np.testing.assert_allclose(d.samples, eager.samples, atol=1e-5)


def test_compiled_language_model_generates_as_eager_and_is_scoped_to_single_calls(small_policy, suite, monkeypatch):
    """One robot's generated and given steps with the language model compiled: the same
    instruction, samples and medoid as eager; the model's own forward is back after every call
    (a batched call never runs the compiled one); a failed compilation warns naming the language
    model and leaves the agent eager with the same results."""
    import torch

    from aqf.eval.agents import Observation
    from aqf.model.compiled import language_model

    model, c = small_policy
    eps, worlds = suite
    lm = language_model(model.backbone)
    rgb = worlds[eps[0].scene_id].renderer(seed=0).rgb(*eps[0].start, rng=np.random.default_rng(0))
    obs = [Observation(rgb, "find the chair", 5, None), Observation(rgb, "find the chair", 6, "turn left")]
    eager = PolicyAgent(model, "eager", num_samples=3, max_new_tokens=6)
    want = [eager.act([o])[0] for o in obs]
    agent = PolicyAgent(model, "compiled", num_samples=3, max_new_tokens=6, compile=True)
    calls = []
    real = torch.compile

    def counting(fn, *a, **k):
        compiled = real(fn, *a, **k)
        if getattr(fn, "__self__", None) is lm:

            def wrapped(*args, **kwargs):
                calls.append(1)
                return compiled(*args, **kwargs)

            return wrapped
        return compiled

    monkeypatch.setattr(torch, "compile", counting)
    for o, w in zip(obs, want):
        got = agent.act([o])[0]
        assert got.instruction == w.instruction and got.ood == w.ood and got.chosen == w.chosen
        np.testing.assert_allclose(got.samples, w.samples, atol=1e-4)
        assert "forward" not in vars(lm)  # the class's forward again after the call
    assert calls and agent._language_model_forward[0] is not None  # the compiled forward ran
    n = len(calls)
    agent.act(obs[:1] * 2)  # a batch: eager
    assert len(calls) == n and "forward" not in vars(lm)

    def broken(*_, **__):
        return lambda *a, **k: (_ for _ in ()).throw(RuntimeError("no C++ compiler"))

    monkeypatch.setattr(torch, "compile", broken)
    fallback = PolicyAgent(model, "fallback", num_samples=3, max_new_tokens=6, compile=True)
    with pytest.warns(RuntimeWarning, match="language model failed"):
        d = fallback.act(obs[:1])[0]
    assert fallback._language_model_forward == (None,) and "forward" not in vars(lm)
    assert d.instruction == want[0].instruction
    np.testing.assert_allclose(d.samples, want[0].samples, atol=1e-5)


def test_compiled_interface_takes_any_instruction_length_without_recompiling(small_policy, suite):
    """A robot's instructions change length from step to step; a recompilation would stall a
    control step for seconds (or, where it fails, drop the agent to eager)."""
    import torch

    from aqf.eval.agents import Observation

    model, c = small_policy
    eps, worlds = suite
    rgb = worlds[eps[0].scene_id].renderer(seed=0).rgb(*eps[0].start, rng=np.random.default_rng(0))
    texts = ["turn left", "stop", "move towards the chair on the left", "go through the door"]
    lengths = {len(model.processor.tokenizer(t, add_special_tokens=False)["input_ids"]) for t in texts}
    assert len(lengths) >= 3  # the instructions really differ in length
    agent = PolicyAgent(model, "compiled", num_samples=2, compile=True)
    eager = PolicyAgent(model, "eager", num_samples=2)
    agent.act([Observation(rgb, "find the chair", 1, texts[0])])  # compiles
    with torch._dynamo.config.patch(error_on_recompile=True), warnings.catch_warnings():
        warnings.simplefilter("error")  # a failed compile would warn and fall back to eager
        for i, text in enumerate(texts[1:]):
            obs = [Observation(rgb, "find the chair", 2 + i, text)]
            got, want = agent.act(obs)[0], eager.act(obs)[0]
            np.testing.assert_allclose(got.samples, want.samples, atol=1e-4)
    assert agent.compile and agent._compiled is not None


def test_latency_variants_change_one_thing_and_restore_it(small_policy):
    import torch

    from aqf.eval.bench import VARIANTS, _variant
    from aqf.model.policy.denoiser import Conv1d, ConvTranspose1d

    model, c = small_policy
    agent = PolicyAgent(model, "v", num_samples=3, compile=True)
    convs = [m for m in model.head.denoiser.modules() if isinstance(m, (Conv1d, ConvTranspose1d))]
    assert any(isinstance(m, ConvTranspose1d) for m in convs)  # the upsampling is switched too
    state = lambda: (
        torch.get_num_threads(),
        agent.sampling_steps,
        agent.num_samples,
        agent.compile,
        agent.dynamic_instruction_length,
        [m.matmul_below for m in convs],
        agent.compile_vision,
        agent.feed_last_token,
        agent.compile_language_model,
    )
    before = state()
    seen = {}
    for v in VARIANTS:
        with _variant(agent, model, v):
            seen[v] = state()
        assert state() == before, v
    assert (
        seen["ddim_steps=10"][1] == 10
        and seen["ddim_steps=4"][1] == 4
        and seen["samples=1"][2] == 1
        and seen["threads=1"][0] == 1
    )
    assert seen["eager"][3] is False and seen["conv=torch"][5] == [0] * len(convs)
    assert seen["interface=static"][4] is False and seen["interface=static"][3] is True
    assert seen["vision=tower"][6] is False and seen["vision=tower"][3] is True
    assert seen["decode=feed_last"][7] is True and seen["decode=feed_last"][:7] == before[:7]
    assert seen["lm=eager"][8] is False and seen["lm=eager"][:8] == before[:8]
    assert seen["as_configured"] == before
    with pytest.raises(ValueError, match="unknown latency variant"):
        with _variant(agent, model, "warp=9"):
            pass


def test_variant_rounds_report_medians_and_paired_ratios(monkeypatch):
    """Rounds of every variant in turn: the median rate, each round's rate, the median of the ratios
    to the same round's configured loop; a variant that fails is reported once and skipped after."""
    import contextlib

    from aqf.eval import bench

    monkeypatch.setattr(bench, "VARIANTS", ("as_configured", "eager", "broken", "ddim_steps=4"))
    speed = {"as_configured": 10.0, "eager": 8.0}
    drift = iter([1.0, 1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 2.0, 0.5, 0.5, 0.5, 0.5])  # per call (warm-up, timed)
    current = {}

    @contextlib.contextmanager
    def fake_variant(agent, model, name):
        if name == "broken":
            raise RuntimeError("no C compiler\nmore")
        current["v"] = name
        yield

    def fake_rate(agent, cfg, episodes, worlds, steps, score=False):
        return speed[current["v"]] * next(drift), {"diffusion_sampling": 20.0}

    monkeypatch.setattr(bench, "_variant", fake_variant)
    monkeypatch.setattr(bench, "single_env_rate", fake_rate)
    from types import SimpleNamespace

    agent = SimpleNamespace(sampling_steps=4)  # the configured DDIM step count: not timed again
    table = bench.variant_table(agent, None, None, [], {}, 5, repeats=3)
    assert table["ddim_steps=4"] == {"same_as": "as_configured"}
    assert table["as_configured"]["runs"] == [10.0, 20.0, 5.0] and table["as_configured"]["control_steps_per_s"] == 10.0
    assert table["eager"]["runs"] == [8.0, 16.0, 4.0] and table["eager"]["ratio"] == pytest.approx(0.8)
    assert table["as_configured"]["ratio"] == 1.0 and table["eager"]["ms_diffusion_sampling"] == 20.0
    assert table["eager"]["ms"] == {"diffusion_sampling": 20.0}
    assert table["broken"] == {"failed": "RuntimeError: no C compiler"}
    with pytest.raises(ValueError, match="repeats must be >= 1"):
        bench.run_bench(None, repeats=0)
