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
* ``{df,aqf}_single_env_control_steps_per_s``: one environment, generated instructions, no
  oracle - one robot's loop, as ``aqf serve`` runs it (``torch.compile``-d fixed-grid vision
  tower, language model, interface and denoiser unless ``compile`` is off; the compilation is in
  ``{df,aqf}_single_env_warmup_s``) - and its stage breakdown ``{df,aqf}_single_env_ms``; the
  rate is the median of ``repeats`` timings and more (``*_runs``: the first timing, then the
  configured loop of each round of variants);
  ``single_env_control_steps_per_s`` is the slower of the models (target >= 15);
* ``{df,aqf}_single_env_variants``: the same loop with one change at a time (threads, the U-Net's
  convolution path, eager instead of compiled, the vision tower's own eager forward
  (``vision=tower``), the language model's eager prefill and decoding (``lm=eager``), the last
  generated token's decode forward that the embedding layer makes unnecessary
  (``decode=feed_last``), the compiled interface with a static instruction length - it recompiles
  when the length changes, as before the length was marked dynamic - fewer DDIM steps, fewer
  samples, the oracle switched on), in ``repeats`` interleaved rounds, each as the median control
  steps/s and the median ratio to the configured loop of the same round.

Closed-loop quality against the sampler's cost is ``aqf eval sampler-sweep``.
"""

from __future__ import annotations

import contextlib
import copy
import platform
import resource
import statistics
import time

import torch

TARGETS: dict = {
    "aqf_control_steps_per_s": (">=", 10.0),
    "df_control_steps_per_s": (">=", 10.0),
    "single_env_control_steps_per_s": (">=", 15.0),
}
STAGES = (
    "render",
    "processor",
    "vision_encoder",
    "lm_prefill",
    "instruction_generation",
    "parse_pack",
    "interface",
    "diffusion_sampling",
    "simulator",
    "oracle",
)


def _models(cfg, checkpoints: list[str]):
    """(short name, PolicyAgent factory args) for the checkpoints or untrained DF and AQF."""
    from aqf.eval.evaluate import evaluation_config
    from aqf.model.modeling_vla import NavVLA, load_policy

    if checkpoints:
        out = []
        for c in checkpoints:
            lp = load_policy(c)
            short = "df" if lp.meta["interface"] == "direct_fusion" else "aqf"
            if any(s == short for s, *_ in out):
                short = f"{short}{len(out)}"
            out.append((short, lp.model, evaluation_config(lp.meta, None, []), True))
        return out
    out = []
    for name, short in (("direct_fusion", "df"), ("action_qformer", "aqf")):
        c = copy.deepcopy(cfg)
        c.policy.interface = name
        out.append((short, NavVLA.from_config(c.policy, c.backbone, c.train.policy.routing, c.seed).eval(), c, False))
    return out


def _run(agent, cfg, episodes, worlds, mode: str, envs: int, max_steps: int | None = None, score: bool = True):
    from aqf.eval.closed_loop import run_closed_loop

    cc = copy.deepcopy(cfg.eval.closed_loop)
    cc.envs, cc.score = envs, score
    if max_steps is not None:
        cc.max_control_steps = max_steps
    return run_closed_loop(agent, episodes, worlds, cfg.sim, cfg.data, cc, mode, seed=cfg.seed)


def single_env_rate(agent, cfg, episodes, worlds, control_steps: int, score: bool = False) -> tuple[float, dict]:
    """(control steps/s, mean ms per stage) of one environment with generated instructions: what one
    robot runs (``score`` False: no oracle). Episodes are run one after another, cycling, until
    ``control_steps`` steps are timed, so a policy that stops early still gives enough steps; the
    scene renderers are built before timing (scene set-up, not a control step)."""
    for w in worlds.values():
        w.renderer(seed=cfg.seed)
    n, seconds, stages, i = 0, 0.0, {}, 0
    while n < control_steps:
        r = _run(agent, cfg, [episodes[i % len(episodes)]], worlds, "generated", 1, control_steps - n, score)
        n, seconds, i = n + len(r.steps), seconds + r.seconds, i + 1
        for k, v in r.timings.items():
            stages[k] = stages.get(k, 0.0) + v
    return n / seconds, {k: 1e3 * v / n for k, v in stages.items()}


@contextlib.contextmanager
def _variant(agent, model, name: str):
    """One change against the configured single-environment loop (restored on exit)."""
    from aqf.model.policy.denoiser import Conv1d, ConvTranspose1d

    threads, steps, samples, compiled = torch.get_num_threads(), agent.sampling_steps, agent.num_samples, agent.compile
    dynamic, vision, feed_last = agent.dynamic_instruction_length, agent.compile_vision, agent.feed_last_token
    compiled_lm = agent.compile_language_model
    convs = [(m, m.matmul_below) for m in model.head.denoiser.modules() if isinstance(m, (Conv1d, ConvTranspose1d))]
    try:
        key, _, value = name.partition("=")
        if key == "threads":
            torch.set_num_threads(int(value))
        elif key == "ddim_steps":
            agent.sampling_steps = int(value)
        elif key == "samples":
            agent.num_samples = int(value)
        elif key == "conv":  # torch's convolution kernels for every batch, eager (a compiled
            agent.compile = False  # graph keeps the path it was traced with): compare with "eager"
            for m, _ in convs:
                m.matmul_below = 0
        elif key == "eager":
            agent.compile = False
        elif key == "vision" and value == "tower":  # compiled interface and denoiser, the vision
            agent.compile_vision = False  # tower's own (eager) forward: before 2026-12-18
        elif key == "lm" and value == "eager":  # everything else compiled, the language model's
            agent.compile_language_model = False  # prefill and decode eager (before 2026-12-22)
        elif key == "decode" and value == "feed_last":  # the last generated token fed for its
            agent.feed_last_token = True  # hidden state, the embedding already (before 2026-12-21)
        elif key == "interface" and value == "static":  # the compiled interface before its length was
            torch._dynamo.reset()  # marked dynamic: recompiles at new lengths (fresh caches)
            agent.dynamic_instruction_length, agent._compiled = False, None
        elif key not in ("as_configured", "oracle"):
            raise ValueError(f"unknown latency variant '{name}'")
        yield
    finally:
        torch.set_num_threads(threads)
        agent.sampling_steps, agent.num_samples = steps, samples
        if agent.dynamic_instruction_length != dynamic:
            torch._dynamo.reset()
            agent.dynamic_instruction_length, agent._compiled = dynamic, None
        for m, below in convs:
            m.matmul_below = below
        agent.compile, agent.compile_vision, agent.feed_last_token = compiled, vision, feed_last
        agent.compile_language_model = compiled_lm


# one change at a time against the configured loop; "oracle" adds the evaluation-only labeling
VARIANTS = (
    "as_configured",
    "oracle",
    "eager",
    "vision=tower",
    "lm=eager",
    "decode=feed_last",
    "interface=static",
    "conv=torch",
    "threads=1",
    "threads=2",
    "ddim_steps=10",
    "ddim_steps=4",
    "ddim_steps=2",
    "samples=4",
    "samples=1",
)


def variant_table(agent, model, cfg, episodes, worlds, control_steps: int, repeats: int) -> dict:
    """Every variant of :data:`VARIANTS`, ``repeats`` rounds of all of them in turn, so that a drift
    of the machine's speed hits each variant alike. Per variant: the median control steps/s, each
    round's rate (``runs``), the median over rounds of its ratio to the same round's configured
    loop (``ratio``) and of each stage's ms per control step (``ms``)."""
    from tqdm import tqdm

    runs: dict[str, list[float]] = {v: [] for v in VARIANTS}
    stages: dict[str, list[dict]] = {v: [] for v in VARIANTS}
    failed: dict[str, str] = {}
    # a DDIM step count that is the configured one is the configured loop: not timed twice
    configured = int(agent.sampling_steps or model.cfg.head.inference_steps)
    same = {v for v in VARIANTS if v.startswith("ddim_steps=") and int(v.partition("=")[2]) == configured}
    name = getattr(agent, "name", "policy")
    # shown in a log file too: the variants run for minutes (a bar hidden off a terminal showed nothing)
    bar = tqdm(total=repeats * len(VARIANTS), desc=f"{name}: one-robot variants", unit="variant", disable=False)
    for _ in range(repeats):
        for v in VARIANTS:
            bar.update(1)
            if v in failed or v in same:
                continue
            try:
                with _variant(agent, model, v):
                    single_env_rate(agent, cfg, episodes, worlds, 2)  # warm-up (and any compilation)
                    rv, sv = single_env_rate(agent, cfg, episodes, worlds, control_steps, score=v == "oracle")
            except Exception as exc:  # noqa: BLE001 — e.g. torch.compile without a C compiler
                failed[v] = f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}"
                continue
            runs[v].append(rv)
            stages[v].append(sv)
    bar.close()
    table: dict = {}
    base = runs["as_configured"]
    for v in VARIANTS:
        if v in failed:
            table[v] = {"failed": failed[v]}
            continue
        if v in same:
            table[v] = {"same_as": "as_configured"}
            continue
        ratios = [r / b for r, b in zip(runs[v], base)] if base else []
        table[v] = {
            "control_steps_per_s": statistics.median(runs[v]),
            "runs": runs[v],
            "ratio": statistics.median(ratios) if ratios else None,
            "ms_diffusion_sampling": statistics.median(st.get("diffusion_sampling", 0.0) for st in stages[v]),
            # per stage, the median over rounds of its ms per control step: a change's own stage
            # moves by more than the loop's round-to-round noise
            "ms": {k: statistics.median(st.get(k, 0.0) for st in stages[v]) for k in sorted(set().union(*stages[v]))},
        }
    return table


def run_bench(
    cfg,
    checkpoints: list[str] | None = None,
    episodes: int = 8,
    envs: int = 8,
    single_env_steps: int = 40,
    variants: bool = True,
    compile: bool = True,
    repeats: int = 3,
) -> dict:
    """The batched closed loop and one robot's loop per model (see the module docstring);
    ``repeats`` timings of the single-environment loop and of each variant, medians reported."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    from aqf.model.agent import PolicyAgent
    from aqf.sim.scenarios import generate_episodes

    torch.manual_seed(cfg.seed)
    res: dict = {
        "preset": cfg.preset,
        "torch_threads": torch.get_num_threads(),
        "machine": platform.machine(),
        "episodes": episodes,
        "envs": envs,
        "single_env_repeats": repeats,
        "scenario": "door_obstacle",
        "domain": "shifted",
    }
    eps, worlds, _ = generate_episodes("door_obstacle", "shifted", episodes, cfg.eval.closed_loop.episode_seed, cfg.sim)
    t0 = time.perf_counter()
    for w in worlds.values():  # scene set-up (GL context, compiled model), not a control step
        w.renderer(seed=cfg.seed)
    res["scene_setup_s"] = time.perf_counter() - t0
    try:
        for short, model, mcfg, trained in _models(cfg, list(checkpoints or [])):
            res[f"{short}_trained"] = trained
            cc = mcfg.eval.closed_loop
            agent = PolicyAgent(model, short, cc.num_samples, cc.sampling_steps, cc.max_new_tokens)
            res[f"{short}_ddim_steps"] = int(cc.sampling_steps or mcfg.policy.head.inference_steps)
            res[f"{short}_samples"] = int(cc.num_samples)
            _run(agent, mcfg, eps[:1], worlds, "generated", 1, 2)  # warm-up (allocator)
            r = _run(agent, mcfg, eps[:episodes], worlds, "generated", envs)
            n = max(1, len(r.steps))
            res[f"{short}_control_steps"] = len(r.steps)
            res[f"{short}_control_steps_per_s"] = len(r.steps) / r.seconds
            for st in STAGES:
                res[f"{short}_ms_{st}"] = 1e3 * r.timings.get(st, 0.0) / n
            res[f"{short}_policy_steps_per_s"] = len(r.steps) / max(1e-9, r.seconds - r.timings.get("oracle", 0.0))
            res[f"{short}_mean_instruction_words"] = sum(len(s.get("instruction", "").split()) for s in r.steps) / n
            # one robot's agent, as `aqf serve` runs it (compiled single-observation path)
            robot = PolicyAgent(model, short, cc.num_samples, cc.sampling_steps, cc.max_new_tokens, compile=compile)
            t0 = time.perf_counter()
            single_env_rate(robot, mcfg, eps, worlds, 4)  # warm-up (and compilation)
            res[f"{short}_single_env_warmup_s"] = time.perf_counter() - t0
            rate, stages = single_env_rate(robot, mcfg, eps, worlds, single_env_steps)
            res[f"{short}_single_env_compiled"] = robot.compile
            res[f"{short}_single_env_ms"] = {k: round(v, 2) for k, v in stages.items()}
            configured = [rate]
            if variants:
                table = variant_table(robot, model, mcfg, eps, worlds, single_env_steps, repeats)
                res[f"{short}_single_env_variants"] = table
                configured += table["as_configured"].get("runs", [])
            else:
                configured += [
                    single_env_rate(robot, mcfg, eps, worlds, single_env_steps)[0] for _ in range(repeats - 1)
                ]
            # the median of every timing of the configured loop: single runs vary +-20% on a shared VM
            res[f"{short}_single_env_control_steps_per_s"] = statistics.median(configured)
            res[f"{short}_single_env_control_steps_per_s_runs"] = configured
    finally:
        for w in worlds.values():
            w.close()
    res["single_env_control_steps_per_s"] = min(
        v for k, v in res.items() if k.endswith("_single_env_control_steps_per_s")
    )
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    res["targets_met"] = {k: (res[k] >= v if op == ">=" else res[k] <= v) for k, (op, v) in TARGETS.items() if k in res}
    return res
