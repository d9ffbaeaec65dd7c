"""Instruction labelers: a deterministic-per-seed implementation of the paper's GPT prompt (its
trajectory-interpretation rules and its two template families), and an optional OpenAI-compatible
chat-completions labeler behind the same interface.

Rule labeler, per sample:

1. The chunk's motion semantics (:func:`aqf.data.semantics.motion_semantics`) give the motion
   template; stop, turn-around, sharp-turn and arc chunks are always described by motion.
2. Otherwise, landmark relations are collected, in this order: a visible doorway the path passes
   through (``go through``), a visible obstacle ahead that the path bends around (``go around``),
   the pathway the path follows (``follow``), a visible near-field goal instance the path approaches
   (``move towards``). A relation is kept only if its phrase is unambiguous (a second visible
   instance of the category must be told apart by side or colour) and its direction agrees with
   the motion (both straight, or the motion veers toward the side the landmark resolves to).
3. With probability ``object_prob`` one of the kept object templates is used, else the motion
   template. The surface string is realised with seeded lexical variety; every emitted string
   parses under :mod:`aqf.data.grammar` (checked).
"""

from __future__ import annotations

import base64
import dataclasses
import io
import json
import os
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from aqf.data.chunks import ActionChunk
from aqf.data.configuration_data import LabelerConfig
from aqf.data.grammar import (
    PATHWAY_NOUNS,
    SURFACES,
    TEMPLATES,
    DirectionContext,
    Instruction,
    Target,
    direction,
    doorway_target,
    normalize,
    object_target,
    parse,
    pathway_target,
    realize,
)
from aqf.data.landmarks import (
    VisibleObject,
    doorway_passed,
    goal_approached,
    obstacle_bypassed,
    pathway_followed,
    view_landmarks,
)
from aqf.data.semantics import MotionSemantics, MotionThresholds, bearing_direction, motion_semantics
from aqf.errors import AQFError
from aqf.sim.robot import Pose, local_to_world
from aqf.sim.scene import SceneSpec

MOTION_ONLY = ("stop", "turn_around", "sharp_turn", "arc")


@dataclass
class LabelInput:
    """Everything a labeler sees for one sample. ``scene`` is None for imported data (motion
    templates only then); ``image`` is only needed by model-based labelers."""

    chunk: ActionChunk
    pose: Pose
    goal_category: str
    task: str
    visible: list[VisibleObject] = field(default_factory=list)
    scene: SceneSpec | None = None
    robot_radius: float = 0.18
    image: np.ndarray | None = None
    # whether the pose already meets the success rule (privileged; None when unknown, e.g. imported
    # data): "stop" then means "you are there", not "the next seconds move little"
    at_goal: bool | None = None


@dataclass
class Label:
    text: str
    instruction: Instruction
    motion: MotionSemantics
    direction: str
    source: str  # rule | openai | fallback


class Labeler(Protocol):
    def label(self, x: LabelInput, rng: np.random.Generator) -> Label: ...


def described_chunk(chunk: ActionChunk, horizon_steps: int | None) -> ActionChunk:
    """The part of ``chunk`` an instruction describes: its first ``horizon_steps`` steps (all when
    None). The policy still predicts the whole chunk; only the label looks nearer."""
    if horizon_steps is None or horizon_steps >= chunk.horizon:
        return chunk
    return ActionChunk(
        chunk.actions[:horizon_steps], chunk.mask[:horizon_steps], chunk.progress[:horizon_steps], chunk.progress_now
    )


def path_world(x: LabelInput) -> np.ndarray:
    """(K + 1, 2) world polyline: the current position, then the valid chunk steps."""
    valid = x.chunk.actions[x.chunk.mask.astype(bool)]
    pts = local_to_world(x.pose, valid[:, :2]) if len(valid) else np.zeros((0, 2))
    return np.vstack([x.pose.xy[None], pts])


def _qualified(
    v: VisibleObject,
    others: list[VisibleObject],
    th: MotionThresholds,
    make,
    rng: np.random.Generator,
    detail_prob: float,
    detail_side_prob: float,
) -> Target | None:
    """A target phrase for ``v`` that no other visible instance matches (None if impossible)."""
    margin = np.deg2rad(15.0)
    if others:
        if v.bearing - max(o.bearing for o in others) >= margin:
            return make(qualifier="left")
        if min(o.bearing for o in others) - v.bearing >= margin:
            return make(qualifier="right")
        if all(o.color != v.color for o in others):
            return make(color=v.color)
        return None
    if rng.random() < detail_prob:
        side = bearing_direction(v.bearing, th)
        qual = {"left": "left", "right": "right", "straight": "ahead"}.get(side)
        return make(qualifier=qual) if rng.random() < detail_side_prob or not v.color else make(color=v.color)
    return make()


def compatible_direction(template: str, obj_dir: str | None, motion: MotionSemantics) -> bool:
    """Whether an object template's direction agrees with the chunk's motion (the labeler's rule;
    the closed-loop direction metrics judge object templates by it too)."""
    if obj_dir is None:
        return False
    if obj_dir == motion.direction:
        return True
    if template == "go_around":
        # passing an obstacle: any mild motion that does not head towards its side
        toward = {"left": "right", "right": "left"}.get(obj_dir)
        return motion.template in ("move_forward", "veer", "turn") and motion.direction != toward
    # a straight landmark with a slight veer, or a veer toward a landmark beside the path
    return motion.template in ("move_forward", "veer") and obj_dir in ("straight", motion.side)


def label_motion(x: LabelInput, th: MotionThresholds) -> MotionSemantics:
    """The motion semantics a label describes. With ``x.at_goal`` known, ``stop`` is said exactly at
    the goal: there always, and elsewhere a chunk that moves less than the stop threshold is described
    by its remaining motion (usually "move forward"), so the agent creeps on instead of stopping short."""
    motion = motion_semantics(x.chunk.actions, x.chunk.mask, th)
    if x.at_goal:
        return MotionSemantics("stop", None, "stop", motion.features)
    if x.at_goal is False and motion.template == "stop":
        moving = motion_semantics(
            x.chunk.actions, x.chunk.mask, dataclasses.replace(th, stop_distance=0.0, stop_turn_deg=0.0)
        )
        return (
            moving if moving.template != "stop" else MotionSemantics("move_forward", None, "straight", motion.features)
        )
    return motion


class RuleLabeler:
    """The offline labeler (see the module docstring)."""

    def __init__(self, cfg: LabelerConfig | None = None, thresholds: MotionThresholds | None = None) -> None:
        self.cfg = cfg or LabelerConfig()
        self.th = thresholds or MotionThresholds()

    def object_candidates(
        self, x: LabelInput, motion: MotionSemantics, rng: np.random.Generator
    ) -> list[tuple[Instruction, str]]:
        """Object-template instructions that describe this chunk, each with its resolved direction."""
        if x.scene is None or motion.template in MOTION_ONLY:
            return []
        cfg, scene = self.cfg, x.scene
        path = path_world(x)
        if len(path) < 2:
            return []
        near = [v for v in x.visible if v.distance <= cfg.near_field_m]
        ctx = DirectionContext(view_landmarks(scene, x.pose, x.visible), self.th)
        out: list[tuple[Instruction, str]] = []

        def add(template: str, target: Target | None) -> None:
            if target is None:
                return
            instr = Instruction(template, None, target)
            dirn = direction(instr, ctx)
            if compatible_direction(template, dirn, motion):
                out.append((instr, dirn))

        door = doorway_passed(scene, path, near, cfg.near_field_m)
        if door is not None:
            others = [v for v in near if v.category == "door" and v.object_id != door.object_id]
            add(
                "go_through",
                _qualified(
                    door, others, self.th, lambda **kw: doorway_target(**kw), rng, cfg.detail_prob, cfg.detail_side_prob
                ),
            )
        obst = obstacle_bypassed(scene, x.pose, path, near, x.robot_radius, exclude_category=x.goal_category)
        if obst is not None:
            others = [v for v in x.visible if v.category == obst.category and v.object_id != obst.object_id]
            add(
                "go_around",
                _qualified(
                    obst,
                    others,
                    self.th,
                    lambda **kw: object_target(obst.category, **kw),
                    rng,
                    cfg.detail_prob,
                    cfg.detail_side_prob,
                ),
            )
        if pathway_followed(scene, x.pose, path) is not None:
            add("follow", pathway_target(PATHWAY_NOUNS[int(rng.integers(2))]))
        goal_near = cfg.near_field_m if cfg.goal_near_field_m is None else cfg.goal_near_field_m
        seen = [v for v in x.visible if v.distance <= goal_near]
        for goal in goal_approached(x.pose, path, seen, x.goal_category, scene, goal_near)[:1]:
            others = [v for v in x.visible if v.category == goal.category and v.object_id != goal.object_id]
            add(
                "move_towards",
                _qualified(
                    goal,
                    others,
                    self.th,
                    lambda **kw: object_target(goal.category, **kw),
                    rng,
                    cfg.detail_prob,
                    cfg.detail_side_prob,
                ),
            )
        return out

    def label(self, x: LabelInput, rng: np.random.Generator) -> Label:
        x = dataclasses.replace(x, chunk=described_chunk(x.chunk, self.cfg.horizon_steps))
        motion = label_motion(x, self.th)
        cands = self.object_candidates(x, motion, rng)
        goal = [c for c in cands if c[0].template == "move_towards"]
        u = rng.random()
        if goal and u < self.cfg.goal_object_prob:
            instr, dirn = goal[0]  # the visible goal explains the motion: name it
        elif cands and u < self.cfg.object_prob:
            instr, dirn = cands[int(rng.integers(len(cands)))]
        else:
            instr = Instruction(motion.template, motion.side)
            dirn = motion.direction
        text = realize(instr, None if self.cfg.canonical else rng)
        if parse(text) != instr:  # the grammar is the contract: never emit what it rejects
            raise AQFError(f"labeler produced '{text}', which does not parse back to {instr}")
        return Label(text, instr, motion, dirn, "rule")


# ----------------------------------------------------------------------------- chat-completions labeler
def system_prompt(th: MotionThresholds) -> str:
    """The paper's prompt structure: role, trajectory-interpretation rules, constrained output space."""
    obj = ", ".join(SURFACES[t][0] for t in TEMPLATES[:4])
    mot = ", ".join(SURFACES[t][0].replace("{side}", "left/right") for t in TEMPLATES[4:])
    return (
        "You translate the current view of an indoor robot and its future trajectory into exactly one "
        "concise navigation command.\n"
        "Trajectory: the next waypoints (x forward, y left, metres; heading change in degrees) in the "
        "robot's current frame, one every 0.5 s.\n"
        "Rules: a total heading change of at least "
        f"{th.turn_around_deg:g} degrees or a final point behind the robot means turn around; almost no "
        f"motion (< {th.stop_distance:g} m) means stop; a heading change of at least {th.sharp_turn_deg:g} "
        f"degrees is a sharp turn (or an arc if gradual); {th.turn_deg:g}-{th.sharp_turn_deg:g} degrees is a "
        f"turn; {th.veer_deg:g}-{th.turn_deg:g} degrees is veering slightly; otherwise move forward. Positive y "
        "and positive heading change are left.\n"
        "Prefer an object template when a near-field, unambiguous landmark is visible; otherwise use a "
        "motion template.\n"
        f"Object templates: {obj} (slots are noun phrases such as 'the chair on the left').\n"
        f"Motion templates: {mot}.\n"
        "Answer with the command only, lowercase, no punctuation."
    )


def trajectory_text(chunk: ActionChunk) -> str:
    rows = []
    for k, (a, m) in enumerate(zip(chunk.actions, chunk.mask)):
        if not m:
            break
        rows.append(f"{k + 1}: x={a[0]:+.2f} y={a[1]:+.2f} heading={np.rad2deg(np.arctan2(a[3], a[2])):+.0f}")
    return "\n".join(rows) if rows else "(no motion)"


def _png_data_url(image: np.ndarray) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


class ChatCompletionsLabeler:
    """Asks an OpenAI-compatible ``/chat/completions`` endpoint for the instruction; a reply that
    does not parse under the grammar (or a failed call) falls back to the rule labeler."""

    def __init__(
        self, cfg: LabelerConfig, thresholds: MotionThresholds | None = None, fallback: RuleLabeler | None = None
    ) -> None:
        if not cfg.endpoint or not cfg.model:
            raise AQFError("the chat-completions labeler needs labeler.endpoint and labeler.model")
        self.cfg = cfg
        self.th = thresholds or MotionThresholds()
        self.fallback = fallback or RuleLabeler(cfg, self.th)
        self.stats = {"ok": 0, "unparsable": 0, "failed": 0}

    def request(self, x: LabelInput) -> dict:
        content: list[dict] = [
            {"type": "text", "text": f"Task: {x.task}\nFuture trajectory:\n{trajectory_text(x.chunk)}"}
        ]
        if x.image is not None:
            content.append({"type": "image_url", "image_url": {"url": _png_data_url(x.image)}})
        return {
            "model": self.cfg.model,
            "temperature": 0.7,
            "max_tokens": 24,
            "messages": [{"role": "system", "content": system_prompt(self.th)}, {"role": "user", "content": content}],
        }

    def _post(self, body: dict, seed: int) -> str:
        body = dict(body, seed=seed)
        headers = {"Content-Type": "application/json"}
        key = os.environ.get(self.cfg.api_key_env, "")
        if key:
            headers["Authorization"] = f"Bearer {key}"
        req = urllib.request.Request(
            self.cfg.endpoint.rstrip("/") + "/chat/completions",
            data=json.dumps(body).encode(),
            headers=headers,
            method="POST",
        )
        with urllib.request.urlopen(req, timeout=self.cfg.timeout_s) as resp:
            reply = json.loads(resp.read().decode())
        return str(reply["choices"][0]["message"]["content"])

    def label(self, x: LabelInput, rng: np.random.Generator) -> Label:
        x = dataclasses.replace(x, chunk=described_chunk(x.chunk, self.cfg.horizon_steps))
        motion = label_motion(x, self.th)
        try:
            text = self._post(self.request(x), int(rng.integers(1 << 31)))
        except (urllib.error.URLError, OSError, ValueError, KeyError, IndexError, TypeError):
            self.stats["failed"] += 1
            return self._fallback(x, rng)
        instr = parse(text)
        if instr is None:
            self.stats["unparsable"] += 1
            return self._fallback(x, rng)
        self.stats["ok"] += 1
        ctx = DirectionContext(view_landmarks(x.scene, x.pose, x.visible) if x.scene else [], self.th)
        return Label(normalize(text), instr, motion, direction(instr, ctx) or motion.direction, "openai")

    def _fallback(self, x: LabelInput, rng: np.random.Generator) -> Label:
        lab = self.fallback.label(x, rng)
        lab.source = "fallback"
        return lab


def make_labeler(cfg: LabelerConfig, thresholds: MotionThresholds | None = None) -> Labeler:
    if cfg.kind == "openai":
        return ChatCompletionsLabeler(cfg, thresholds)
    return RuleLabeler(cfg, thresholds)
