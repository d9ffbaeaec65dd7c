"""Evaluation runs on disk: ``aqf eval closed-loop``, ``aqf eval probes`` and ``aqf eval compare``.

Layout of an evaluation folder ``OUT`` (one policy checkpoint)::

    OUT/eval.json                                what was evaluated (checkpoint, model name, settings)
    OUT/closed_loop/episodes/{scenario}.json.gz  the episodes (Habitat ObjectNav layout)
    OUT/closed_loop/{mode}/{scenario}/episodes.json   per-episode outcomes
    OUT/closed_loop/{mode}/{scenario}/steps.jsonl     per-step logs (pose, instructions, OOD, samples,
                                                 chosen trajectory, collisions, timings)
    OUT/probes/samples.jsonl, OUT/probes/items.json
    OUT/figures/*.png, *.gif
    OUT/results.json, results.csv, results.md

Each (mode, scenario) block and the probe block is written atomically once complete, and a re-run
with the same settings skips the completed blocks (an interrupted evaluation resumes); different
settings in an existing folder are refused (use another ``--out``).
"""

from __future__ import annotations

import json
import zlib
from dataclasses import asdict
from pathlib import Path

import numpy as np

from aqf.errors import ConfigError
from aqf.io import atomic_write_json, atomic_write_text, ensure_writable_dir, read_json
from aqf.run_folder import RunFolder
from aqf.tracking import check_installed

POLICY_INFERENCE_KEYS = {"head.inference_steps", "head.num_samples", "head.sampler"}


# --------------------------------------------------------------------------- loading
def model_name(policy, routing: str | None) -> str:
    """A readable model name from a policy's config (:class:`~aqf.model.configuration_vla.PolicyConfig`) and its
    gradient routing: the interface, its ablation and a non-default routing."""
    from aqf.model.interfaces.registry import interface_spec

    spec = interface_spec(policy.interface)
    name = spec.display_name
    tags = spec.describe(policy.interface_config) if spec.describe else []
    if tags:
        name += " (" + ", ".join(tags) + ")"
    if routing and routing != "full_update":
        name += f" [{routing}]"
    return name


def _flatten(tree: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in tree.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def check_preset_compatible(ckpt_cfg, preset_cfg, preset: str) -> None:
    """Refuses a preset whose model, backbone or camera differ from the checkpoint's (the policy
    would see other inputs or not fit); inference-only head settings may differ."""
    from aqf.typed_config import to_dict

    a, b = to_dict(ckpt_cfg), to_dict(preset_cfg)
    fa, fb = _flatten(a["sim"]["camera"]), _flatten(b["sim"]["camera"])
    bad = [f"sim.camera.{k}" for k in sorted(fa) if fa.get(k) != fb.get(k)]
    for section in ("backbone", "policy"):
        fa, fb = _flatten(a[section]), _flatten(b[section])
        bad += [
            f"{section}.{k}"
            for k in sorted(set(fa) | set(fb))
            if k not in POLICY_INFERENCE_KEYS and k != "source" and fa.get(k) != fb.get(k)
        ]
    if bad:
        shown = ", ".join(f"{k} (checkpoint {_get(a, k)!r}, preset {_get(b, k)!r})" for k in bad[:4])
        raise ConfigError(
            f"preset '{preset}' is incompatible with this checkpoint: {shown}"
            f"{' and more' if len(bad) > 4 else ''}; evaluate without --preset (the preset it was "
            "trained with) or with a compatible one"
        )


def _get(tree: dict, dotted: str):
    for part in dotted.split("."):
        tree = tree.get(part, {}) if isinstance(tree, dict) else None
    return tree


def split_overrides(overrides: list[str]) -> tuple[list[str], list[str]]:
    """(``eval.*`` overrides, the others): the evaluation's own settings, and the policy's."""
    ev = [o for o in overrides if o.split("=", 1)[0].startswith("eval.")]
    return ev, [o for o in overrides if o not in ev]


def evaluation_config(meta: dict, preset: str | None, overrides: list[str]):
    """The AQFConfig an evaluation of the policy with metadata ``meta`` runs under.

    The policy's own sections (``seed``, ``backbone``, ``policy``) and its training world from the
    provenance (``sim``, ``data``, ``train``) are laid over ``preset``'s config - by default the
    preset the policy was trained with, which supplies the evaluation settings (``eval.*``); an
    explicit ``preset`` must be compatible with the checkpoint (:func:`check_preset_compatible`).
    ``eval.*`` overrides apply last; the others change the policy's settings (inference only, see
    :func:`aqf.model.modeling_vla.load_policy`)."""
    from aqf.config import AQFConfig, list_presets, load_config
    from aqf.model.checkpoint import model_config_tree
    from aqf.typed_config import apply_overrides, from_dict, to_dict

    eval_over, model_over = split_overrides(overrides)
    trained = meta["provenance"].get("preset")
    base = preset if preset is not None else (trained if trained in list_presets() else None)
    if preset is None and base is None:
        print(
            f"note: the policy's preset {trained!r} is not a shipped preset; evaluation settings are the "
            "defaults (pass --preset to choose them)"
        )
    base_tree = to_dict(load_config(base)) if base is not None else to_dict(AQFConfig())
    tree = apply_overrides(model_config_tree(meta, base_tree), model_over)
    if preset is not None:
        check_preset_compatible(from_dict(AQFConfig, tree), load_config(preset, model_over), preset)
    return from_dict(AQFConfig, apply_overrides(tree, eval_over))


def load_for_eval(checkpoint: str, preset: str | None, overrides: list[str], device: str = "cpu"):
    """(LoadedPolicy, cfg): the policy and the configuration to evaluate it under
    (:func:`evaluation_config`)."""
    from aqf.model.checkpoint import read_policy_meta
    from aqf.model.modeling_vla import load_policy

    meta = read_policy_meta(checkpoint)  # clear errors before anything heavy
    cfg = evaluation_config(meta, preset, list(overrides))
    lp = load_policy(checkpoint, device, overrides=split_overrides(list(overrides))[1])
    return lp, cfg


# --------------------------------------------------------------------------- run folder
def _identity(kind: str, checkpoint: str, lp, cfg, name: str) -> dict:
    """What an evaluation folder holds: the checkpoint and model, the settings every block shares
    (``common``) and the settings of this block kind (``closed_loop`` or ``probes``)."""
    from aqf.data.store import config_digest

    block = asdict(cfg.eval.closed_loop) if kind == "closed_loop" else asdict(cfg.eval.probes)
    return {
        "checkpoint": str(Path(checkpoint).resolve()),
        "model": name,
        "interface": lp.meta["interface"],
        "routing": lp.meta["routing"],
        "checkpoint_step": lp.meta.get("step"),
        "common": config_digest(
            {
                "policy_head": asdict(cfg.policy.head),
                "seed": cfg.seed,
                "sim": asdict(cfg.sim),
                "labeler": asdict(cfg.data.labeler),
                "bootstrap": cfg.eval.bootstrap,
            }
        ),
        kind: config_digest(block),
    }


def _settings_differences(old: dict, identity: dict) -> list[str]:
    # an evaluation folder gathers parts (closed loop, probes): only settings both record must agree
    return [f"{k} differ" for k in identity if k in old and old[k] != identity[k]]


def prepare_run(out: str | Path, identity: dict) -> Path:
    """Creates or reopens an evaluation folder; refuses one whose recorded settings differ."""
    folder = RunFolder(
        out, "eval.json", "an evaluation with other settings", "choose another --out (nothing was changed)"
    )
    old = folder.check(identity, _settings_differences, foreign_ok=None) or {}
    if old != {**old, **identity} or not folder.record_path.exists():
        folder.write({**old, **identity})
    return ensure_writable_dir(folder.root)


def _write_jsonl(path: Path, rows: list[dict]) -> None:
    atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in rows))


def frame_rng(seed: int, episode_id: str):
    """The sensor-noise stream the runner used for an episode's frames (for figures and replays)."""
    key = zlib.crc32(episode_id.encode())
    return lambda step: np.random.default_rng([seed, key, int(step), 2])


# --------------------------------------------------------------------------- closed loop
def evaluate_closed_loop(
    checkpoint: str,
    out: str | Path,
    preset: str | None = None,
    overrides: list[str] | None = None,
    modes: list[str] | None = None,
    name: str | None = None,
    device: str = "cpu",
    show_progress: bool = True,
) -> dict:
    """Runs every configured scenario in every mode; returns the results dict (also written)."""
    from aqf.model.agent import PolicyAgent

    overrides = list(overrides or [])
    modes = _check_modes(modes)
    lp, cfg = load_for_eval(checkpoint, preset, overrides, device)
    check_closed_loop_config(cfg)
    check_installed(cfg.train.report_to)
    name = name or model_name(lp.model.cfg, lp.meta["routing"])
    out = prepare_run(out, _identity("closed_loop", checkpoint, lp, cfg, name))
    run_closed_loop_blocks(
        out, cfg, PolicyAgent.for_closed_loop(lp.model, cfg.eval.closed_loop, name), modes, show_progress
    )
    res = write_results(out, cfg.train.report_to)
    _card_closed_loop(checkpoint, res)
    return res


def _card_closed_loop(checkpoint: str, res: dict) -> None:
    """Adds the success table to the checkpoint's model card (skipped, with a note, where the
    checkpoint folder is read-only: the evaluation's own results are complete without it)."""
    from aqf.model.checkpoint import read_policy_meta
    from aqf.model.model_card import write_model_card

    table = {
        mode: {sc: {"success": m["success"]} for sc, m in per.items() if "success" in m}
        for mode, per in res.get("closed_loop", {}).items()
    }
    try:
        write_model_card(
            checkpoint, read_policy_meta(checkpoint), closed_loop={"domain": res.get("domain"), "closed_loop": table}
        )
    except OSError as exc:
        print(f"note: the model card of '{checkpoint}' was not updated ({exc.strerror or exc})")


def evaluate_baselines(
    out: str | Path,
    preset: str = "tiny",
    overrides: list[str] | None = None,
    modes: list[str] | None = None,
    show_progress: bool = True,
) -> dict:
    """Runs only the reference agents (oracle, always "turn left", visible-goal rule) on the configured
    scenarios: the floor and ceiling of a benchmark without any policy (``aqf eval baselines``)."""
    from aqf.config import load_config
    from aqf.data.store import config_digest

    cfg = load_config(preset, list(overrides or []) + ["eval.closed_loop.baselines=true"])
    modes = _check_modes(modes)
    check_closed_loop_config(cfg)
    check_installed(cfg.train.report_to)
    ident = {
        "checkpoint": None,
        "model": "baselines",
        "interface": None,
        "routing": None,
        "checkpoint_step": None,
        "common": config_digest(
            {
                "seed": cfg.seed,
                "sim": asdict(cfg.sim),
                "labeler": asdict(cfg.data.labeler),
                "bootstrap": cfg.eval.bootstrap,
            }
        ),
        "closed_loop": config_digest(asdict(cfg.eval.closed_loop)),
    }
    out = prepare_run(out, ident)
    run_closed_loop_blocks(out, cfg, None, modes, show_progress)
    return write_results(out, cfg.train.report_to)


def _check_modes(modes: list[str] | None) -> list[str]:
    from aqf.eval.configuration_eval import INSTRUCTION_MODES

    modes = list(modes or INSTRUCTION_MODES)
    for m in modes:
        if m not in INSTRUCTION_MODES:
            raise ConfigError(f"unknown instruction mode '{m}' (choose from {', '.join(INSTRUCTION_MODES)})")
    return modes


def check_closed_loop_config(cfg) -> None:
    from aqf.sim.domains import get_domain
    from aqf.sim.scenarios import CLOSED_LOOP_SCENARIOS, LONG_SCENARIOS, check_scenario

    cc = cfg.eval.closed_loop
    for sc in cc.scenarios:
        check_scenario(sc)
        if sc not in CLOSED_LOOP_SCENARIOS + LONG_SCENARIOS:
            raise ConfigError(
                f"scenario '{sc}' is not a closed-loop test scenario "
                f"(choose from {', '.join(CLOSED_LOOP_SCENARIOS + LONG_SCENARIOS)})"
            )
    get_domain(cc.domain)


def run_closed_loop_blocks(out: Path, cfg, agent, modes: list[str], show_progress: bool = True) -> None:
    """Every (agent, mode, scenario) block not yet on disk: ``agent`` (a policy, or None) and, with
    ``eval.closed_loop.baselines``, the reference agents under ``closed_loop/baselines/NAME``. The
    episodes of a scenario are generated once and shared by every agent."""
    from tqdm import tqdm

    from aqf.eval.agents import baseline_agents
    from aqf.eval.closed_loop import run_closed_loop
    from aqf.sim.episodes import save_episodes
    from aqf.sim.scenarios import episode_file_meta, generate_episodes, goals_by_category

    cc = cfg.eval.closed_loop
    modes = _check_modes(modes)
    baselines = (
        baseline_agents(cc.num_samples, cfg.policy.head.horizon, cfg.sim.controller.waypoint_dt) if cc.baselines else []
    )
    blocks = ([(agent, out / "closed_loop")] if agent is not None else []) + [
        (b, out / "closed_loop" / "baselines" / baseline_slug(b.name)) for b in baselines
    ]
    total = len(cc.scenarios) * len(modes) * cc.episodes * len(blocks)
    desc = f"closed loop {agent.name if agent is not None else 'baselines'}"
    bar = tqdm(total=total, unit="ep", desc=desc, disable=not show_progress, dynamic_ncols=True)
    try:
        for sc in cc.scenarios:
            todo = [
                (a, root, m) for a, root in blocks for m in modes if not (root / m / sc / "episodes.json").is_file()
            ]
            bar.update((len(blocks) * len(modes) - len(todo)) * cc.episodes)
            if not todo:
                continue
            eps, worlds, stats = generate_episodes(sc, cc.domain, cc.episodes, cc.episode_seed, cfg.sim)
            ep_file = out / "closed_loop" / "episodes" / f"{sc}.json.gz"
            ep_file.parent.mkdir(parents=True, exist_ok=True)
            save_episodes(
                ep_file, eps, goals_by_category(eps, worlds), episode_file_meta(cfg.sim, cc.episode_seed, stats)
            )
            try:
                for a, root, mode in todo:
                    bar.set_postfix(scenario=sc, mode=mode, agent=a.name)
                    res = run_closed_loop(
                        a, eps, worlds, cfg.sim, cfg.data, cc, mode, seed=cfg.seed, progress=bar.update
                    )
                    d = root / mode / sc
                    d.mkdir(parents=True, exist_ok=True)
                    _write_jsonl(d / "steps.jsonl", res.steps)
                    if a is agent:
                        _scenario_figures(out, sc, mode, res, worlds, cfg)
                        atomic_write_json(
                            d / "timings.json",
                            {"seconds": res.seconds, "control_steps": len(res.steps), "stage_seconds": res.timings},
                        )
                    atomic_write_json(d / "episodes.json", {"episodes": res.episodes})  # last: marks the block done
            finally:
                for w in worlds.values():
                    w.close()
    finally:
        bar.close()


def baseline_slug(name: str) -> str:
    """A baseline agent's folder name under ``closed_loop/baselines``."""
    return "".join(c if c.isalnum() else "_" for c in name.lower()).strip("_")


def _scenario_figures(out: Path, scenario: str, mode: str, res, worlds: dict, cfg) -> None:
    from aqf.eval.figures import (
        Pinhole,
        episode_frames,
        first_person_overlay,
        save_gif,
        side_by_side,
        step_caption,
        topdown_overlay,
    )
    from aqf.plotting import save_png
    from aqf.sim.robot import Pose

    cc = cfg.eval.closed_loop
    fig = out / "figures"
    by_ep: dict[str, list[dict]] = {}
    for s in res.steps:
        by_ep.setdefault(s["episode_id"], []).append(s)
    for k, ep in enumerate(res.episodes[: max(cc.gif_episodes, 1 if cc.overlay_steps else 0)]):
        steps = by_ep.get(ep["episode_id"], [])
        world = worlds.get(ep["scene_id"])
        if world is None or not steps:
            continue
        cam = Pinhole.of(cfg.sim.camera, world.scene.visual)
        rng = frame_rng(cfg.seed, ep["episode_id"])
        if k < cc.gif_episodes:
            frames = episode_frames(world, ep, steps, cam, cfg.seed, rng)
            if frames:
                save_gif(frames, fig / f"rollout_{mode}_{scenario}_{k}.gif")
        if k == 0:
            trail = np.asarray(ep["trail"], dtype=np.float64).reshape(-1, 3)
            for j, s in enumerate([s for s in steps if "samples" in s][: cc.overlay_steps]):
                pose = Pose(*s["pose"])
                rgb = world.renderer(seed=cfg.seed).rgb(pose.x, pose.y, pose.yaw, rng=rng(s["step"]))
                samples = np.asarray(s["samples"])
                fp = first_person_overlay(rgb, samples, s["chosen"], cam)
                td = topdown_overlay(
                    world.scene,
                    pose,
                    samples,
                    s["chosen"],
                    trail[: s.get("trail_index", 0) + 1],
                    world.cfg.robot.radius,
                )
                save_png(side_by_side(fp, td, step_caption(s)), fig / f"overlay_{mode}_{scenario}_step{s['step']}.png")


# --------------------------------------------------------------------------- probes
def evaluate_probes(
    checkpoint: str,
    out: str | Path,
    preset: str | None = None,
    overrides: list[str] | None = None,
    name: str | None = None,
    device: str = "cpu",
    show_progress: bool = True,
) -> dict:
    """Scores the policy on every fixed-instruction probe; returns the results dict (also written)."""
    from tqdm import tqdm

    from aqf.eval.probes import probe_items, probe_metrics, run_probes
    from aqf.model.agent import PolicyAgent

    lp, cfg = load_for_eval(checkpoint, preset, list(overrides or []), device)
    pc = cfg.eval.probes
    items = probe_items(pc, cfg.sim.robot.radius, cfg.data.motion)  # validates families and domains first
    check_installed(cfg.train.report_to)
    name = name or model_name(lp.model.cfg, lp.meta["routing"])
    out = prepare_run(out, _identity("probes", checkpoint, lp, cfg, name))
    d = out / "probes"
    if not (d / "metrics.json").is_file():
        agent = PolicyAgent(lp.model, name, pc.num_samples, pc.sampling_steps)
        with tqdm(
            total=len(items), unit="pair", desc=f"probes {name}", disable=not show_progress, dynamic_ncols=True
        ) as bar:
            res = run_probes(agent, cfg.sim, cfg.data.motion, pc, seed=cfg.seed, progress=bar.update, items=items)
        d.mkdir(parents=True, exist_ok=True)
        _write_jsonl(d / "samples.jsonl", res.samples)
        atomic_write_json(d / "items.json", {"items": res.items}, indent=None)
        _probe_figures(out, res, cfg)
        metrics = {**probe_metrics(res.samples, cfg.seed), "baselines": _probe_baselines(items, cfg)}
        atomic_write_json(d / "metrics.json", metrics)  # last: marks the block done
    else:
        metrics = read_json(d / "metrics.json")
        if "baselines" not in metrics:  # a folder from before the baselines: add them (no policy needed)
            atomic_write_json(d / "metrics.json", {**metrics, "baselines": _probe_baselines(items, cfg)})
    return write_results(out, cfg.train.report_to)


def _probe_baselines(items, cfg) -> dict:
    """The probes' trivial baselines (:mod:`aqf.eval.probe_baselines`) on the same items."""
    from aqf.eval.probe_baselines import probe_baselines, side_word_bearing_deg

    step_m = cfg.sim.robot.max_speed * cfg.sim.controller.waypoint_dt  # one chunk step at top speed
    side_deg = side_word_bearing_deg(cfg.data.motion.straight_deg, cfg.sim.camera.hfov_deg)
    return probe_baselines(items, cfg.eval.probes, cfg.data.motion, cfg.policy.head.horizon, step_m, side_deg)


def _probe_figures(out: Path, res, cfg) -> None:
    """Overlays of the first items of each family (first-person frame and top-down map)."""
    from aqf.eval.figures import Pinhole, first_person_overlay, side_by_side, topdown_overlay
    from aqf.eval.probes import FAMILIES, item_key
    from aqf.plotting import save_png
    from aqf.sim.probes import build_probe
    from aqf.sim.render import SceneRenderer
    from aqf.sim.robot import Pose

    pc = cfg.eval.probes
    seen: dict[str, int] = {}
    for it in res.items:
        fam = it["family"]
        if seen.get(fam, 0) >= pc.overlays:
            continue
        seen[fam] = seen.get(fam, 0) + 1
        scene = build_probe(FAMILIES[fam], it["domain"], it["scene_seed"], cfg.sim.robot.radius, pc.views)
        pose = Pose(*it["pose"])
        key = item_key(scene.name, it["view"], it["instruction"])
        with SceneRenderer(scene, cfg.sim.camera, cfg.sim.render, seed=cfg.seed) as r:
            rgb = r.rgb(pose.x, pose.y, pose.yaw, rng=np.random.default_rng([cfg.seed, key, 1]))
        samples = np.asarray(it["samples"])
        ok = sum(s["correct"] for s in it["scores"])
        fp = first_person_overlay(rgb, samples, it["chosen"], Pinhole.of(cfg.sim.camera, scene.visual))
        td = topdown_overlay(scene, pose, samples, it["chosen"], None, cfg.sim.robot.radius, scale=40.0)
        cap = f'{fam} ({it["domain"]}): "{it["instruction"]}" - {ok}/{len(samples)} samples correct'
        save_png(side_by_side(fp, td, cap), out / "figures" / f"probe_{fam}_{seen[fam] - 1}.png")


def write_results(out: str | Path, report_to: list[str] | None = None) -> dict:
    """Writes the folder's results; their numbers also go to the trackers of ``report_to``
    (``train.report_to``, :func:`aqf.tracking.log_summary`)."""
    from aqf.eval.results import write_run_results
    from aqf.tracking import log_summary

    res = write_run_results(Path(out))
    if report_to:
        log_summary(
            report_to,
            out,
            f"eval:{Path(out).name}",
            {k: res[k] for k in ("closed_loop", "probes", "baselines", "timing") if k in res},
            step=int(res.get("checkpoint_step") or 0),
        )
    return res
