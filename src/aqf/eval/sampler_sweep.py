"""``aqf eval sampler-sweep``: what the diffusion sampler's cost buys in closed loop.

For every point of a grid of DDIM steps x samples per observation, the policy runs the same
given-instruction episodes (every scenario of ``eval.closed_loop``, ``episodes`` each, shifted
domain by default); per point the folder records task success and action-direction correctness
(Wilson 95% intervals), SPL, collisions and the diffusion sampler's milliseconds per control step.
Given instructions isolate the action side: the instruction is the oracle's at every point, so a
difference between points is the sampler's.

The folder is resumable: each (point, scenario) block is written atomically
(``points/steps{K}_samples{N}/{scenario}.json``), then the point's summary
(``points/steps{K}_samples{N}.json``); finished blocks and points are skipped on a re-run; a
folder made for another checkpoint or other settings is refused.
``sweep.json`` / ``sweep.md`` / ``sweep.png`` are rewritten from the points at the end.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

from aqf.errors import ConfigError
from aqf.io import atomic_write_json, atomic_write_text

DEFAULT_STEPS = (1, 2, 4, 10)
DEFAULT_SAMPLES = (1, 4, 8)


def point_name(steps: int, samples: int) -> str:
    return f"steps{int(steps)}_samples{int(samples)}"


def _check_grid(steps, samples) -> tuple[list[int], list[int]]:
    steps, samples = sorted({int(k) for k in steps}), sorted({int(n) for n in samples})
    if not steps or not samples:
        raise ConfigError("the sampler sweep needs at least one DDIM step count and one sample count")
    if min(steps) < 1 or min(samples) < 1:
        raise ConfigError(f"DDIM steps and samples must be >= 1, got steps {steps}, samples {samples}")
    return steps, samples


def run_sampler_sweep(
    checkpoint: str,
    out: str | Path,
    steps=DEFAULT_STEPS,
    samples=DEFAULT_SAMPLES,
    preset: str | None = None,
    overrides: list[str] | None = None,
    device: str = "cpu",
    show_progress: bool = True,
) -> dict:
    """Runs the missing points of the grid into ``out`` and returns the sweep summary."""
    from tqdm import tqdm

    from aqf.eval.closed_loop import run_closed_loop
    from aqf.eval.evaluate import _identity, check_closed_loop_config, load_for_eval, model_name, prepare_run
    from aqf.model.agent import PolicyAgent
    from aqf.sim.scenarios import generate_episodes

    steps, samples = _check_grid(steps, samples)
    lp, cfg = load_for_eval(checkpoint, preset, list(overrides or []), device)
    check_closed_loop_config(cfg)
    if max(steps) > cfg.policy.head.train_timesteps:
        raise ConfigError(f"DDIM steps {max(steps)} exceed the head's {cfg.policy.head.train_timesteps} training steps")
    cc = copy.deepcopy(cfg.eval.closed_loop)
    name = model_name(lp.model.cfg, lp.meta["routing"])
    ident = _identity("closed_loop", checkpoint, lp, cfg, name) | {"kind": "sampler_sweep"}
    out = prepare_run(out, ident)
    pdir = out / "points"
    pdir.mkdir(exist_ok=True)
    grid = [(k, n) for k in steps for n in samples]
    todo = [(k, n) for k, n in grid if not (pdir / f"{point_name(k, n)}.json").is_file()]
    agent = PolicyAgent.for_closed_loop(lp.model, cfg.eval.closed_loop, name)

    def block_file(k: int, n: int, sc: str) -> Path:
        return pdir / point_name(k, n) / f"{sc}.json"

    bar = tqdm(
        total=len(todo) * len(cc.scenarios) * cc.episodes,
        unit="ep",
        desc=f"sampler sweep {name}",
        disable=not show_progress,
        dynamic_ncols=True,
    )
    try:
        for sc in cc.scenarios:
            blocks = [(k, n) for k, n in todo if not block_file(k, n, sc).is_file()]
            bar.update((len(todo) - len(blocks)) * cc.episodes)
            if not blocks:
                continue
            eps, worlds, _ = generate_episodes(sc, cc.domain, cc.episodes, cc.episode_seed, cfg.sim)
            try:
                for k, n in blocks:
                    agent.sampling_steps, agent.num_samples = k, n
                    bar.set_postfix(scenario=sc, steps=k, samples=n)
                    r = run_closed_loop(
                        agent, eps, worlds, cfg.sim, cfg.data, cc, "given", seed=cfg.seed, progress=bar.update
                    )
                    block_file(k, n, sc).parent.mkdir(exist_ok=True)
                    atomic_write_json(
                        block_file(k, n, sc),
                        {
                            "episodes": r.episodes,
                            "seconds": r.seconds,
                            "sampling_s": r.timings.get("diffusion_sampling", 0.0),
                            "steps": [{key: st.get(key) for key in STEP_KEYS} for st in r.steps],
                        },
                    )
            finally:
                for w in worlds.values():
                    w.close()
        for k, n in todo:
            blocks = {sc: json.loads(block_file(k, n, sc).read_text()) for sc in cc.scenarios}
            atomic_write_json(pdir / f"{point_name(k, n)}.json", point_summary(k, n, blocks, cc.envs, cfg.seed))
    finally:
        bar.close()
    return write_sweep(out, name, grid, cc)


# the episode id: step rates are clustered by episode (aqf.eval.metrics.step_rate)
STEP_KEYS = ("episode_id", "generated", "ood", "instruction_direction_correct", "action_direction_correct", "scenario")


def point_summary(k: int, n: int, blocks: dict[str, dict], envs: int, seed: int) -> dict:
    """One grid point's metrics from its per-scenario blocks."""
    from aqf.eval.metrics import scenario_metrics

    episodes = [e for b in blocks.values() for e in b["episodes"]]
    steps = [st for b in blocks.values() for st in b["steps"]]
    m = scenario_metrics(episodes, steps, seed=seed)
    return {
        "ddim_steps": k,
        "samples": n,
        "episodes": m["episodes"],
        "control_steps": m["control_steps"],
        "success": m["success"],
        "action_direction": m["action_direction"],
        "spl": m["spl"],
        "collisions": m["collisions"],
        "by_scenario": {
            sc: scenario_metrics(b["episodes"], b["steps"], seed=seed)["success"] for sc, b in blocks.items()
        },
        "ms_diffusion_sampling_per_control_step": 1e3
        * sum(b["sampling_s"] for b in blocks.values())
        / max(1, len(steps)),
        "envs": envs,
        "seconds": sum(b["seconds"] for b in blocks.values()),
    }


def write_sweep(out: Path, name: str, grid: list[tuple[int, int]], cc) -> dict:
    """sweep.json, sweep.md and sweep.png from the points on disk."""
    points = [json.loads((out / "points" / f"{point_name(k, n)}.json").read_text()) for k, n in grid]
    summary = {
        "model": name,
        "mode": "given",
        "domain": cc.domain,
        "scenarios": list(cc.scenarios),
        "episodes_per_scenario": cc.episodes,
        "points": points,
    }
    atomic_write_json(out / "sweep.json", summary)
    atomic_write_text(out / "sweep.md", sweep_table(summary))
    sweep_plot(summary, out / "sweep.png")
    return summary


def _pct(r: dict) -> str:
    if r["n"] == 0:
        return "n/a"
    return f"{100 * r['value']:.1f} [{100 * r['lo']:.1f}, {100 * r['hi']:.1f}] ({r['k']}/{r['n']})"


def sweep_table(summary: dict) -> str:
    """The Markdown table of a sweep (one row per point)."""
    eps = summary["points"][0]["episodes"] if summary["points"] else 0
    lines = [
        f"Sampler sweep of {summary['model']}: given instructions, {summary['domain']} domain, "
        f"{', '.join(summary['scenarios'])} ({summary['episodes_per_scenario']} episodes each, {eps} per point); "
        "rates in % with Wilson 95% intervals.",
        "",
        "| DDIM steps | samples | success | action direction | SPL | sampler ms / control step |",
        "|---|---|---|---|---|---|",
    ]
    for p in summary["points"]:
        lines.append(
            f"| {p['ddim_steps']} | {p['samples']} | {_pct(p['success'])} | {_pct(p['action_direction'])} "
            f"| {p['spl']['value']:.3f} | {p['ms_diffusion_sampling_per_control_step']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def sweep_plot(summary: dict, path: Path) -> Path:
    """Success and action-direction correctness against DDIM steps, one line per sample count."""
    from aqf.plotting import pyplot, save_figure

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    by_n: dict[int, list[dict]] = {}
    for p in summary["points"]:
        by_n.setdefault(p["samples"], []).append(p)
    for ax, key, title in ((axes[0], "success", "task success"), (axes[1], "action_direction", "action direction")):
        for n, pts in sorted(by_n.items()):
            pts = sorted(pts, key=lambda q: q["ddim_steps"])
            pts = [q for q in pts if q[key]["n"] > 0]
            x = [q["ddim_steps"] for q in pts]
            v = [100 * q[key]["value"] for q in pts]
            lo = [100 * (q[key]["value"] - q[key]["lo"]) for q in pts]
            hi = [100 * (q[key]["hi"] - q[key]["value"]) for q in pts]
            ax.errorbar(x, v, yerr=[lo, hi], marker="o", capsize=3, label=f"{n} samples")
        ax.set_xscale("log")
        xs = sorted({p["ddim_steps"] for p in summary["points"]})
        ax.set_xticks(xs)
        ax.set_xticklabels([str(k) for k in xs])
        ax.set_xlabel("DDIM steps")
        ax.set_ylabel("%")
        ax.set_ylim(0, 100)
        ax.set_title(f"{title} (given instructions, 95% CI)")
        ax.legend(fontsize=8)
    fig.suptitle(f"{summary['model']}: sampler cost vs closed-loop quality", fontsize=10)
    return save_figure(fig, path)
