"""Fixed-instruction action-generation probes (paper §4.3, Supplement B.1).

The paper's three families, and one diagnostic family, on the probe scenes of
:mod:`aqf.sim.probes`, each scene built in every configured domain and scene seed, from ``views``
start poses:

* ``directional_control`` on ``bifurcation``: "turn left|right", "make a sharp left|right turn";
* ``object_grounding`` on ``object_grounding``: "move towards the {category}" for every object
  in the room (the task names the same object): the policy must find the named object in the frame;
* ``motion_templates`` on ``hallway``: "move forward", "follow the hallway", "veer slightly
  left|right";
* ``object_located`` (a diagnostic, not one of the paper's): the ``object_grounding`` items with
  the target's side in the labeler's words ("move towards the fridge on the left" / "ahead" / "on
  the right": :func:`target_side`, the labeler's 15-degree rule on the bearing of the object's
  centre), the form every object instruction of the tiny and study presets' data takes. The
  paper's probe targets are "visually specified" (Supplement B.1, e.g. "move towards the
  whiteboard in the corner"), but in these scenes of 3-4 objects in a row the side word nearly
  names the target: a straight line at the side word's bearing, blind to the frame, meets the rule
  in most items (``side_word_line`` in :mod:`aqf.eval.probe_baselines`). So this family measures
  following the words, and ``object_grounding`` finding the object; scored by the same rule, it is
  kept out of ``overall``, which pools the paper's three families (:data:`PAPER_FAMILIES`).

The instruction is given (teacher-forced) and every image-instruction pair is sampled
``num_samples`` times; each sample is scored by :mod:`aqf.eval.probe_rules` (correctness,
collision, quality) and so is the representative (medoid) sample.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Callable

import numpy as np

from aqf.data.grammar import Instruction, object_target, pathway_target, realize
from aqf.data.semantics import MotionThresholds, bearing_direction
from aqf.data.tasks import task_text
from aqf.errors import check_choice
from aqf.eval import probe_rules as rules
from aqf.eval.configuration_eval import ProbeConfig
from aqf.eval.metrics import bootstrap_mean
from aqf.model.decision import Agent, Observation
from aqf.sim.configuration_sim import SimConfig
from aqf.sim.domains import get_domain
from aqf.sim.probes import build_probe
from aqf.sim.robot import Pose, world_to_local
from aqf.sim.scene import SceneSpec
from aqf.stats import cluster_rate_of, wilson_rate

FAMILIES = {
    "directional_control": "bifurcation",
    "object_grounding": "object_grounding",
    "motion_templates": "hallway",
    "object_located": "object_grounding",
}
PAPER_FAMILIES = ("directional_control", "object_grounding", "motion_templates")
OBJECT_FAMILIES = ("object_grounding", "object_located")  # scored by the endpoint-region rule
FAMILY_TITLES = {
    "directional_control": "Directional control",
    "object_grounding": "Object grounding",
    "motion_templates": "Motion templates",
    "object_located": "Object located by its side (diagnostic)",
}
SIDE_QUALIFIER = {"left": "left", "right": "right", "straight": "ahead"}  # the labeler's words
DIRECTIONAL = [
    (Instruction("turn", "left"), "left"),
    (Instruction("turn", "right"), "right"),
    (Instruction("sharp_turn", "left"), "left"),
    (Instruction("sharp_turn", "right"), "right"),
]
MOTION = [
    (Instruction("move_forward"), "straight"),
    (Instruction("follow", target=pathway_target("hallway")), "straight"),
    (Instruction("veer", "left"), "left"),
    (Instruction("veer", "right"), "right"),
]
PROBE_TASK_CATEGORY = "door"  # task text of the scenes without a goal object


def check_family(name: str) -> str:
    return check_choice("probe family", name, tuple(FAMILIES))


@dataclass
class ProbeItem:
    """One image-instruction pair. ``target``: the side, the endpoint region or the expected direction."""

    family: str
    scene: SceneSpec
    view: int
    pose: Pose
    instruction: str
    task: str
    target: str

    @property
    def key(self) -> str:
        return item_key(self.scene.name, self.view, self.instruction)


def item_key(scene_name: str, view: int, instruction: str) -> int:
    """The integer that seeds an item's frame noise and sampling noise."""
    return zlib.crc32(f"{scene_name}/v{view}/{instruction}".encode())


def endpoint_region(obj) -> str:
    """The name of ``obj``'s endpoint region in an object-probe scene (:mod:`aqf.sim.probes`)."""
    return f"endpoint_{obj.index}_{obj.category}"


def target_object(item: "ProbeItem"):
    """The scene object an object-probe item names (its ``target`` is the object's endpoint region)."""
    return next(o for o in item.scene.objects if endpoint_region(o) == item.target)


def target_side(pose: Pose, obj, motion: MotionThresholds | None = None) -> str:
    """``left`` / ``straight`` / ``right``: the side of ``obj``'s centre seen from ``pose``, by the
    rule the labeler names a target's side with (:func:`aqf.data.semantics.bearing_direction`)."""
    x, y = world_to_local(pose, np.asarray(obj.center, dtype=np.float64)[None])[0]
    side = bearing_direction(float(np.arctan2(y, x)), motion)
    if side not in SIDE_QUALIFIER:
        raise ValueError(f"probe object {obj.category!r} is behind the view pose ({side})")
    return side


def _object_pairs(fam: str, scene: SceneSpec, pose: Pose, motion) -> list[tuple[str, str, str]]:
    """(instruction, endpoint region, category) for every object of an object-probe scene."""
    pairs = []
    for o in scene.objects:
        where = SIDE_QUALIFIER[target_side(pose, o, motion)] if fam == "object_located" else None
        text = realize(Instruction("move_towards", target=object_target(o.category, qualifier=where)))
        pairs.append((text, endpoint_region(o), o.category))
    return pairs


def probe_items(
    pcfg: ProbeConfig, robot_radius: float = 0.18, motion: MotionThresholds | None = None
) -> list[ProbeItem]:
    """Every (family, domain, scene seed, view, instruction) pair of the config, in a fixed order
    (``motion``: the direction thresholds that name an object's side; default the data's)."""
    items = []
    for fam in pcfg.families:
        check_family(fam)
        for domain in pcfg.domains:
            get_domain(domain)
            for sseed in pcfg.scene_seeds:
                scene = build_probe(FAMILIES[fam], domain, int(sseed), robot_radius, pcfg.views)
                if fam not in OBJECT_FAMILIES:
                    table = DIRECTIONAL if fam == "directional_control" else MOTION
                    pairs = [(realize(i), t, PROBE_TASK_CATEGORY) for i, t in table]
                for v, (x, y, yaw) in enumerate(scene.views):
                    pose = Pose(x, y, yaw)
                    if fam in OBJECT_FAMILIES:  # the located family's words depend on the view
                        pairs = _object_pairs(fam, scene, pose, motion)
                    for text, target, cat in pairs:
                        items.append(ProbeItem(fam, scene, v, pose, text, task_text(cat), target))
    return items


def score_sample(item: ProbeItem, trajectory: np.ndarray, pcfg: ProbeConfig, th=None) -> dict:
    """Correctness, collision and quality of one sampled trajectory for ``item``."""
    regions = item.scene.regions
    if item.family == "directional_control":
        correct = rules.commits_to_side(item.pose, trajectory, item.target, regions, th)
    elif item.family in OBJECT_FAMILIES:
        correct = rules.reaches_endpoint(item.pose, trajectory, item.target, regions, pcfg.ray_length_m)
    else:
        correct = rules.forward_traversal(trajectory, item.target, pcfg.min_forward_m, th)
    return {
        "correct": bool(correct),
        "collision": rules.collides(rules.world_polyline(item.pose, trajectory), item.scene.forbidden),
        "quality": rules.smoothness(trajectory),
    }


@dataclass
class ProbeResult:
    samples: list[dict]  # one per sampled trajectory
    items: list[dict]  # one per image-instruction pair (with all samples, for figures)


class ProbeRenderer:
    """Each probe item's frame and observation as ``aqf eval probes`` gives them: one renderer per
    scene, and per item its own render-noise seed and sampling seed (from ``seed`` and the item's
    key), so that diagnostics asking other questions of the same items see the same frames."""

    def __init__(self, sim: SimConfig, seed: int = 0) -> None:
        self.sim, self.seed = sim, int(seed)
        self._renderers: dict = {}

    def frame(self, item: ProbeItem) -> np.ndarray:
        """(H, W, 3) uint8: the item's camera frame."""
        from aqf.sim.render import SceneRenderer

        r = self._renderers.get(item.scene.name)
        if r is None:
            r = self._renderers[item.scene.name] = SceneRenderer(
                item.scene, self.sim.camera, self.sim.render, seed=self.seed
            )
        p = item.pose
        return r.rgb(p.x, p.y, p.yaw, rng=np.random.default_rng([self.seed, item.key, 1]))

    def observation(self, item: ProbeItem, given_instruction: bool = True) -> Observation:
        """The item's observation; without ``given_instruction`` the agent generates its own
        instruction from the task (the paper's closed-loop mode)."""
        noise = int(np.random.SeedSequence([self.seed, item.key, 2]).generate_state(1)[0] >> 1)
        return Observation(self.frame(item), item.task, noise, item.instruction if given_instruction else None)

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    def __enter__(self) -> "ProbeRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def run_probes(
    agent: Agent,
    sim: SimConfig,
    motion: MotionThresholds,
    pcfg: ProbeConfig,
    seed: int = 0,
    batch: int = 8,
    progress: Callable[[int], None] | None = None,
    items: list[ProbeItem] | None = None,
) -> ProbeResult:
    """Scores ``agent`` on every probe item (``sim``: camera, renderer and robot; ``motion``: the
    direction thresholds; ``items``: :func:`probe_items` of ``pcfg``, when the caller has built them
    already)."""
    items = probe_items(pcfg, sim.robot.radius, motion) if items is None else items
    samples, records = [], []
    with ProbeRenderer(sim, seed) as frames:
        for lo in range(0, len(items), batch):
            chunk = items[lo : lo + batch]
            obs = [frames.observation(it) for it in chunk]
            for it, d in zip(chunk, agent.act(obs)):
                scores = [score_sample(it, s, pcfg, motion) for s in d.samples]
                for k, sc in enumerate(scores):
                    samples.append(
                        {
                            "family": it.family,
                            "domain": it.scene.domain,
                            "scene": it.scene.name,
                            "view": it.view,
                            "instruction": it.instruction,
                            "target": it.target,
                            "sample": k,
                            "representative": k == d.chosen,
                            **sc,
                        }
                    )
                records.append(
                    {
                        "family": it.family,
                        "domain": it.scene.domain,
                        "scene": it.scene.name,
                        "scene_seed": it.scene.seed,
                        "view": it.view,
                        "pose": [it.pose.x, it.pose.y, it.pose.yaw],
                        "instruction": it.instruction,
                        "target": it.target,
                        "chosen": d.chosen,
                        "samples": np.round(d.samples, 3).tolist(),
                        "scores": scores,
                    }
                )
            if progress:
                progress(len(chunk))
    return ProbeResult(samples, records)


def probe_item_key(sample: dict) -> tuple:
    """The image-instruction item a sample belongs to (the probe's unit of independence: its
    ``num_samples`` samples share the frame, the instruction and the sampling noise's seed)."""
    return (
        sample["family"],
        sample["domain"],
        sample["scene"],
        sample["view"],
        sample["instruction"],
        repr(sample["target"]),
    )


def _item_rate(rows: list[dict], event: Callable[[dict], bool], seed: int) -> dict:
    """Rate of ``event`` over the samples of ``rows`` with the bootstrap interval over items
    (within families), and the per-item counts ``clusters`` (``[k, n, family]``)."""
    est, clusters = cluster_rate_of(rows, probe_item_key, event, "items", stratum_key="family", seed=seed)
    return {**est.as_dict(), "clusters": clusters}


def correct_and_collision_free(sample: dict) -> bool:
    """The probe's strict score: the sample meets its family's rule and enters no forbidden region."""
    return bool(sample["correct"]) and not bool(sample["collision"])


def probe_metrics(samples: list[dict], seed: int = 0) -> dict:
    """Per family and overall (the paper's three families pooled, :data:`PAPER_FAMILIES`):
    correctness, collision and correct-and-collision-free rates over all samples with their
    bootstrap intervals over image-instruction items (:func:`probe_item_key`; the 8 samples of an
    item are not independent; stratified by family where families are pooled), the representative
    (medoid) samples' rates (one per item: Wilson over items), and mean quality (bootstrap over
    samples); also per domain."""

    def block(rows: list[dict]) -> dict:
        rep = [r for r in rows if r["representative"]]
        return {
            "samples": len(rows),
            "pairs": len(rep),
            "correctness": _item_rate(rows, lambda r: r["correct"], seed),
            "correct_collision_free": _item_rate(rows, correct_and_collision_free, seed),
            "representative_correctness": wilson_rate(sum(r["correct"] for r in rep), len(rep), "items").as_dict(),
            "representative_correct_collision_free": wilson_rate(
                sum(correct_and_collision_free(r) for r in rep), len(rep), "items"
            ).as_dict(),
            "collision": _item_rate(rows, lambda r: r["collision"], seed),
            "quality": bootstrap_mean([r["quality"] for r in rows], seed=seed).as_dict(),
        }

    out: dict = {"families": {}, "overall": block([r for r in samples if r["family"] in PAPER_FAMILIES])}
    for fam in dict.fromkeys(r["family"] for r in samples):
        rows = [r for r in samples if r["family"] == fam]
        out["families"][fam] = block(rows)
        out["families"][fam]["by_domain"] = {
            dom: block([r for r in rows if r["domain"] == dom]) for dom in dict.fromkeys(r["domain"] for r in rows)
        }
    return out
