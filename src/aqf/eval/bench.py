"""``aqf bench inference``: closed-loop control speed of the full perception -> instruction ->
action loop, per process.

For DF and AQF (trained checkpoints with ``--checkpoint``, else untrained tiny models built here,
whose instructions run to the token cap: the worst case), ``episodes`` door-obstacle episodes in the
shifted domain run with generated instructions and ``envs`` environments per batched policy call:

* ``{df,aqf}_control_steps_per_s``: control steps (observation -> instruction -> 8 samples ->
  executed prefix) per second of wall time, everything included (rendering, the oracle labeler
  the metrics need, the controller);
* ``{df,aqf}_ms_{stage}``: mean milliseconds per control step of each stage: ``render``,
  ``processor`` (image + text to tensors), ``vision_encoder``, ``lm_prefill`` (the LM part of the
  prompt forward), ``instruction_generation`` (decoding), ``parse_pack``, ``interface``,
  ``diffusion_sampling`` (DDIM steps for all samples + medoid), ``simulator`` (controller and
  collision checks), ``oracle`` (evaluation only: expert replanning + labeler);
* ``{df,aqf}_policy_steps_per_s``: the same without the oracle (what a deployed robot would run);
* ``{df,aqf}_control_steps_per_s_one_env``: one environment at a time (no batching);
* with ``sweep_steps`` and checkpoints: given-instruction success and action-direction correctness
  against the number of DDIM sampling steps.
"""

from __future__ import annotations

import copy
import platform
import resource

import torch

TARGETS: dict = {"aqf_control_steps_per_s": (">=", 10.0), "df_control_steps_per_s": (">=", 10.0)}
STAGES = ("render", "processor", "vision_encoder", "lm_prefill", "instruction_generation", "parse_pack", "interface",
          "diffusion_sampling", "simulator", "oracle")


def _models(cfg, checkpoints: list[str]):
    """(short name, PolicyAgent factory args) for the checkpoints or untrained DF and AQF."""
    from aqf.model.checkpoint import load_policy
    from aqf.train.train_policy import build_model
    if checkpoints:
        out = []
        for c in checkpoints:
            lp = load_policy(c)
            short = "df" if lp.meta["interface"] == "direct_fusion" else "aqf"
            if any(s == short for s, *_ in out):
                short = f"{short}{len(out)}"
            out.append((short, lp.model, lp.cfg, True))
        return out
    out = []
    for name, short in (("direct_fusion", "df"), ("action_qformer", "aqf")):
        c = copy.deepcopy(cfg)
        c.policy.interface = name
        out.append((short, build_model(c).eval(), c, False))
    return out


def _run(agent, cfg, episodes, worlds, mode: str, envs: int, max_steps: int | None = None):
    from aqf.eval.closed_loop import run_closed_loop
    cc = copy.deepcopy(cfg.eval.closed_loop)
    cc.envs = envs
    if max_steps is not None:
        cc.max_control_steps = max_steps
    return run_closed_loop(agent, episodes, worlds, cfg, cc, mode, seed=cfg.seed)


def run_bench(cfg, checkpoints: list[str] | None = None, episodes: int = 8, envs: int = 8,
              sweep_steps: list[int] | None = None, sweep_episodes: int = 8) -> dict:
    from aqf.eval.agents import PolicyAgent
    from aqf.eval.metrics import scenario_metrics
    from aqf.sim.scenarios import generate_episodes
    torch.manual_seed(cfg.seed)
    res: dict = {"preset": cfg.preset, "torch_threads": torch.get_num_threads(), "machine": platform.machine(),
                 "episodes": episodes, "envs": envs, "scenario": "door_obstacle", "domain": "shifted"}
    eps, worlds, _ = generate_episodes("door_obstacle", "shifted", max(episodes, sweep_episodes), cfg.eval.closed_loop.episode_seed,
                                       cfg.sim)
    try:
        for short, model, mcfg, trained in _models(cfg, list(checkpoints or [])):
            res[f"{short}_trained"] = trained
            cc = mcfg.eval.closed_loop
            agent = PolicyAgent(model, mcfg, short, cc.num_samples, cc.sampling_steps, cc.max_new_tokens)
            _run(agent, mcfg, eps[:1], worlds, "generated", 1, 2)              # warm-up (GL, allocator)
            r = _run(agent, mcfg, eps[:episodes], worlds, "generated", envs)
            n = max(1, len(r.steps))
            res[f"{short}_control_steps"] = len(r.steps)
            res[f"{short}_control_steps_per_s"] = len(r.steps) / r.seconds
            for st in STAGES:
                res[f"{short}_ms_{st}"] = 1e3 * r.timings.get(st, 0.0) / n
            res[f"{short}_policy_steps_per_s"] = len(r.steps) / max(1e-9, r.seconds - r.timings.get("oracle", 0.0))
            res[f"{short}_mean_instruction_words"] = sum(len(s.get("instruction", "").split()) for s in r.steps) / n
            r1 = _run(agent, mcfg, eps[:2], worlds, "generated", 1, 10)
            res[f"{short}_control_steps_per_s_one_env"] = len(r1.steps) / r1.seconds
            if trained and sweep_steps:
                sweep = {}
                for k in sweep_steps:
                    agent.sampling_steps = int(k)
                    rs = _run(agent, mcfg, eps[:sweep_episodes], worlds, "given", envs)
                    m = scenario_metrics(rs.episodes, rs.steps)
                    sweep[str(k)] = {"success": m["success"], "action_direction": m["action_direction"],
                                     "control_steps_per_s": len(rs.steps) / rs.seconds,
                                     "ms_diffusion_sampling": 1e3 * rs.timings.get("diffusion_sampling", 0.0)
                                     / max(1, len(rs.steps))}
                    res[f"{short}_success_ddim{k}"] = m["success"]["value"]
                res[f"{short}_sampling_steps_sweep"] = sweep
    finally:
        for w in worlds.values():
            w.close()
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    res["targets_met"] = {k: (res[k] >= v if op == ">=" else res[k] <= v) for k, (op, v) in TARGETS.items() if k in res}
    return res
