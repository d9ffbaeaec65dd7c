"""Where the object-grounding probe fails (issue 17): the probe's own items, asked four ways.

For every ``object_grounding`` probe item of a trained policy (the scenes, views and noise seeds
of ``aqf eval probes``):

1. ``object_grounding``: the probe as it ships ("move towards the fridge", teacher-forced);
2. ``object_located``: the same items with the target's side in the labeler's words ("move towards
   the fridge on the left" / "ahead"; the probes' diagnostic family, :func:`aqf.eval.probes.target_side`);
3. ``generated``: the backbone writes the instruction from the task text ("find the fridge"), the
   paper's closed-loop mode, on the same frames;
4. the backbone alone: which of the three side continuations of the probe's words ("... on the
   left" / "... ahead" / "... on the right") its language model finds likelier given the frame,
   against the target's side.

Per variant: correctness over all samples (the probe's rule), whether the medoid chunk's direction
is the target's side, and the end waypoint's bearing against the target's. Geometric references on
the same items: a line at the target, at a random object, at a random object on the target's side
(knowing the side and seeing the objects, not which is which), at the side word's bearing (the
words only, blind to the frame), and the data's own expert (``aqf.sim.expert``) driving from the
view pose to the named object: its first chunk.

    python docs/results/object-grounding/og_diagnostic.py POLICY_DIR OUT.json
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from dataclasses import replace

import numpy as np
import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("policy")
    ap.add_argument("out")
    ap.add_argument("--variants", default="object_grounding,object_located,generated")
    args = ap.parse_args(argv)

    from aqf.eval.evaluate import load_for_eval
    from aqf.eval.metrics import rate
    from aqf.eval.probes import probe_items, run_probes
    from aqf.model.agent import PolicyAgent

    torch.manual_seed(0)
    lp, cfg = load_for_eval(args.policy, None, [], "cpu")
    pc = replace(cfg.eval.probes, families=["object_grounding", "object_located"])
    th = cfg.data.motion
    every = probe_items(pc, cfg.sim.robot.radius, th)
    by_family = {f: [it for it in every if it.family == f] for f in pc.families}
    items = by_family["object_grounding"]
    side_of, bearing_of, geo = _geometry(items, cfg, pc, th)
    out: dict = {
        "policy": args.policy,
        "items": len(items),
        "num_samples": pc.num_samples,
        "target_sides": dict(Counter(side_of.values())),
        "geometric": geo,
        "variants": {},
    }
    agent = PolicyAgent(lp.model, "policy", pc.num_samples, pc.sampling_steps)
    for variant in args.variants.split(","):
        if variant == "generated":
            samples, records, texts = _run_generated(agent, items, cfg, pc, th)
        else:
            res = run_probes(agent, cfg.sim, th, pc, seed=cfg.seed, items=by_family[variant])
            samples, records, texts = res.samples, res.items, None
        out["variants"][variant] = _summary(items, samples, records, side_of, bearing_of, th, rate)
        if texts is not None:
            out["variants"][variant]["generated_instructions"] = dict(texts.most_common(12))
        print(variant, json.dumps(out["variants"][variant]["correctness_all_samples"]), flush=True)
    out["backbone_side_likelihood"] = _side_likelihood(lp.model, agent.builder, items, side_of, cfg, rate)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print(json.dumps({k: v for k, v in out.items() if k != "variants"}, indent=1))
    return 0


def _geometry(items, cfg, pc, th):
    """Each item's target side and bearing, and the geometric references' rates."""
    from aqf.data.chunks import chunk_at
    from aqf.data.semantics import bearing_direction
    from aqf.eval.probe_baselines import SIDE_WORD_BEARING_DEG, line_chunk, region_bearing
    from aqf.eval.probes import score_sample, target_object, target_side
    from aqf.sim.expert import run_expert
    from aqf.sim.world import World

    H = cfg.policy.head.horizon
    step_m = cfg.sim.robot.max_speed * cfg.sim.controller.waypoint_dt
    stride = int(round(cfg.sim.controller.waypoint_dt / cfg.sim.robot.sim_dt))
    names = ("aim_at_target", "random_object", "random_object_on_target_side", "side_word_line", "expert_chunk")
    hits: dict[str, list[float]] = {n: [] for n in names}
    side_of, bearing_of, worlds = {}, {}, {}
    for it in items:
        target = target_object(it)
        side = side_of[it.key] = target_side(it.pose, target, th)
        regs = {k: v for k, v in it.scene.regions.items() if k.startswith("endpoint_")}
        b = {k: region_bearing(it, v) for k, v in regs.items()}
        bearing_of[it.key] = float(np.rad2deg(b[it.target]))
        hit = {k: score_sample(it, line_chunk(b[k], H, step_m), pc, th)["correct"] for k in regs}
        same = [k for k in regs if bearing_direction(b[k], th) == bearing_direction(b[it.target], th)]
        sign = {"left": 1.0, "straight": 0.0, "right": -1.0}[side]
        word_line = line_chunk(sign * np.deg2rad(SIDE_WORD_BEARING_DEG), H, step_m)
        w = worlds.get(it.scene.name) or worlds.setdefault(it.scene.name, World(it.scene, cfg.sim))
        chunk = chunk_at(run_expert(w, it.pose, target.category).poses, 0, stride, H)
        hits["aim_at_target"].append(hit[it.target])
        hits["random_object"].append(float(np.mean(list(hit.values()))))
        hits["random_object_on_target_side"].append(float(np.mean([hit[k] for k in same])))
        hits["side_word_line"].append(score_sample(it, word_line, pc, th)["correct"])
        hits["expert_chunk"].append(chunk.mask.any() and score_sample(it, chunk.actions[chunk.mask], pc, th)["correct"])
    return side_of, bearing_of, {n: float(np.mean(v)) for n, v in hits.items()}


def _summary(items, samples, records, side_of, bearing_of, th, rate) -> dict:
    from aqf.data.semantics import motion_semantics

    correct = [s["correct"] for s in samples]
    dirs, agree, err, reach = Counter(), [], [], []
    for it, rec in zip(items, records):
        d = motion_semantics(np.asarray(rec["samples"][rec["chosen"]]), th=th).direction
        dirs[d] += 1
        agree.append(d == side_of[it.key])
        for s in np.asarray(rec["samples"]):  # every sample's end waypoint
            end = s[-1, :2]
            reach.append(float(np.hypot(*end)))
            err.append(float(np.rad2deg(np.arctan2(end[1], end[0]))) - bearing_of[it.key])
    err = np.asarray(err)
    return {
        "correctness_all_samples": rate(sum(correct), len(correct)).as_dict(),
        "medoid_direction_is_target_side": rate(sum(agree), len(agree)).as_dict(),
        "medoid_directions": dict(dirs),
        # end-waypoint bearing minus the target's endpoint-region bearing (degrees, left positive)
        "end_bearing_error_deg": {
            "median_abs": float(np.median(np.abs(err))),
            "mean_signed": float(err.mean()),
            "within_10deg": float(np.mean(np.abs(err) < 10)),
        },
        "end_distance_m_median": float(np.median(reach)),
    }


def _frames(items, cfg):
    """The items' frames exactly as ``aqf eval probes`` renders them."""
    from aqf.eval.probes import ProbeRenderer

    with ProbeRenderer(cfg.sim, cfg.seed) as frames:
        return [frames.frame(it) for it in items]


def _run_generated(agent, items, cfg, pc, th):
    """The probe items in the paper's generated mode: the backbone writes the instruction from the
    task, on the probe's own frames and noise seeds."""
    from aqf.eval.probes import ProbeRenderer, score_sample

    samples, records, texts = [], [], Counter()
    with ProbeRenderer(cfg.sim, cfg.seed) as frames:
        for lo in range(0, len(items), 8):
            chunk = items[lo : lo + 8]
            obs = [frames.observation(it, given_instruction=False) for it in chunk]
            for it, d in zip(chunk, agent.act(obs)):
                texts[d.instruction] += 1
                samples += [score_sample(it, s, pc, th) for s in d.samples]
                records.append({"samples": d.samples.tolist(), "chosen": d.chosen})
    return samples, records, texts


@torch.no_grad()
def _side_likelihood(model, builder, items, side_of, cfg, rate) -> dict:
    """Which side continuation of the probe's words the backbone's language model prefers."""
    from aqf.data.grammar import Instruction, object_target, realize
    from aqf.eval.probes import SIDE_QUALIFIER
    from aqf.model.modeling_vla import BACKBONE_INPUTS

    hits, picks = [], Counter()
    for frame, it in zip(_frames(items, cfg), items):
        category = it.target.split("_", 2)[2]
        scores = {}
        for side, word in SIDE_QUALIFIER.items():
            text = realize(Instruction("move_towards", target=object_target(category, qualifier=word)))
            batch = builder.collate([builder.encode(frame, it.task, text)], "right")
            logits = model.backbone(**{k: batch[k] for k in BACKBONE_INPUTS}).logits[0, :-1]
            labels = batch["labels"][0, 1:]
            keep = labels >= 0
            scores[side] = float(torch.log_softmax(logits.float(), -1)[keep].gather(1, labels[keep][:, None]).sum())
        best = max(scores, key=scores.get)
        picks[best] += 1
        hits.append(best == side_of[it.key])
    return {"accuracy": rate(sum(hits), len(hits)).as_dict(), "picks": dict(picks)}


if __name__ == "__main__":
    sys.exit(main())
