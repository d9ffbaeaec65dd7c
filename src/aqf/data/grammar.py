"""The instruction grammar: the paper's two template families, their slot vocabularies, parsing
(anything that does not parse is out of distribution), direction and seeded lexical realisation.

Object family (``FORMAT_OBJECT``)::

    move towards {goal}      follow {pathway}      go through {doorway}      go around {obstacle}

Motion family (``FORMAT_NO_OBJECT``)::

    move forward    veer slightly left|right    turn left|right    make a sharp left|right turn
    arc left|right  turn around                 stop

Slots are noun phrases ``the [colour] NOUN [qualifier]``: ``{goal}`` and ``{obstacle}`` name an
object category (with synonyms: "the couch" is a sofa), ``{pathway}`` a hallway or corridor,
``{doorway}`` a doorway; the qualifier ("on the left", "on your right", "ahead") disambiguates
between instances. A few lexical variants of the template words parse too ("move toward", "head
towards", "go straight", "pass through"); :func:`realize` picks the canonical form most often.

Strings are lower-cased, whitespace-collapsed and stripped of one trailing period before matching;
anything else (a second clause, an unknown noun, a missing slot) makes :func:`parse` return None.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from aqf.data.semantics import MOTION_TEMPLATES, SIDED_TEMPLATES, MotionThresholds, bearing_direction
from aqf.sim.domains import DOMAINS
from aqf.sim.objects import CATEGORIES

OBJECT_TEMPLATES: tuple[str, ...] = ("move_towards", "follow", "go_through", "go_around")
TEMPLATES: tuple[str, ...] = OBJECT_TEMPLATES + MOTION_TEMPLATES
FAMILIES = {**{t: "object" for t in OBJECT_TEMPLATES}, **{t: "motion" for t in MOTION_TEMPLATES}}

# Surface forms: the first is canonical. "{side}" is left/right, "{slot}" a noun phrase.
SURFACES: dict[str, tuple[str, ...]] = {
    "move_towards": ("move towards {slot}", "move toward {slot}", "head towards {slot}"),
    "follow": ("follow {slot}",),
    "go_through": ("go through {slot}", "pass through {slot}"),
    "go_around": ("go around {slot}", "move around {slot}"),
    "move_forward": ("move forward", "go forward", "go straight"),
    "veer": ("veer slightly {side}",),
    "turn": ("turn {side}",),
    "sharp_turn": ("make a sharp {side} turn",),
    "arc": ("arc {side}",),
    "turn_around": ("turn around",),
    "stop": ("stop",),
}
CANONICAL_PROB = 0.6

# Nouns per slot kind; the first noun of each entry is canonical.
OBJECT_NOUNS: dict[str, tuple[str, ...]] = {
    "chair": ("chair",),
    "table": ("table",),
    "fridge": ("fridge", "refrigerator"),
    "sofa": ("sofa", "couch"),
    "bed": ("bed",),
    "tv": ("tv", "television"),
    "toilet": ("toilet",),
    "plant": ("plant", "potted plant"),
    "cabinet": ("cabinet", "cupboard"),
    "door": ("door",),
}
PATHWAY_NOUNS: tuple[str, ...] = ("hallway", "corridor", "passage")
DOORWAY_NOUNS: tuple[str, ...] = ("doorway", "door", "open door")
QUALIFIERS: dict[str, tuple[str, ...]] = {
    "left": ("on the left", "on your left", "to the left"),
    "right": ("on the right", "on your right", "to the right"),
    "ahead": ("ahead", "in front of you"),
}
COLORS: tuple[str, ...] = tuple(sorted({name for d in DOMAINS.values() for name, _ in d.palette}))
assert set(OBJECT_NOUNS) == set(CATEGORIES)

SlotKind = Literal["object", "pathway", "doorway"]
SLOT_OF_TEMPLATE: dict[str, SlotKind] = {
    "move_towards": "object",
    "follow": "pathway",
    "go_through": "doorway",
    "go_around": "object",
}


@dataclass(frozen=True)
class Target:
    """The noun phrase of an object template. ``category`` is the object category ("door" for a
    doorway, None for a pathway); ``noun`` the canonical noun of the phrase."""

    kind: SlotKind
    noun: str
    category: str | None = None
    color: str | None = None
    qualifier: Literal["left", "right", "ahead"] | None = None


@dataclass(frozen=True)
class Instruction:
    template: str
    side: Literal["left", "right"] | None = None
    target: Target | None = None

    @property
    def family(self) -> str:
        return FAMILIES[self.template]

    def __post_init__(self) -> None:
        if self.template not in FAMILIES:
            raise ValueError(f"unknown template '{self.template}' (choose from {', '.join(TEMPLATES)})")
        if (self.template in SIDED_TEMPLATES) != (self.side in ("left", "right")):
            raise ValueError(
                f"template '{self.template}' {'needs' if self.template in SIDED_TEMPLATES else 'takes no'} side"
            )
        if (self.template in OBJECT_TEMPLATES) != (self.target is not None):
            raise ValueError(
                f"template '{self.template}' {'needs' if self.template in OBJECT_TEMPLATES else 'takes no'} target"
            )
        if self.target is not None and self.target.kind != SLOT_OF_TEMPLATE[self.template]:
            raise ValueError(
                f"template '{self.template}' takes a {SLOT_OF_TEMPLATE[self.template]} slot, got {self.target.kind}"
            )


def object_target(category: str, color: str | None = None, qualifier: str | None = None) -> Target:
    return Target("object", OBJECT_NOUNS[category][0], category, color, qualifier)


def pathway_target(noun: str = "hallway", qualifier: str | None = None) -> Target:
    return Target("pathway", noun, None, None, qualifier)


def doorway_target(qualifier: str | None = None, color: str | None = None) -> Target:
    return Target("doorway", "doorway", "door", color, qualifier)


# ----------------------------------------------------------------------------- parsing
def _alt(words) -> str:
    return "|".join(re.escape(w) for w in sorted(words, key=len, reverse=True))


_NOUN_TO_CATEGORY = {n: c for c, ns in OBJECT_NOUNS.items() for n in ns}
_QUAL_TO_SIDE = {q: s for s, qs in QUALIFIERS.items() for q in qs}
_COLOR = f"(?:(?P<color>{_alt(COLORS)}) )?"
_QUAL = f"(?: (?P<qual>{_alt(_QUAL_TO_SIDE)}))?"
_SLOT_RE = {
    "object": re.compile(f"the {_COLOR}(?P<noun>{_alt(_NOUN_TO_CATEGORY)}){_QUAL}"),
    "pathway": re.compile(f"the (?P<noun>{_alt(PATHWAY_NOUNS)}){_QUAL}"),
    "doorway": re.compile(f"the {_COLOR}(?P<noun>{_alt(DOORWAY_NOUNS)}){_QUAL}"),
}


def _compile_templates() -> list[tuple[str, re.Pattern]]:
    out = []
    for template, forms in SURFACES.items():
        for form in forms:
            pat = re.escape(form).replace(re.escape("{side}"), "(?P<side>left|right)")
            pat = pat.replace(re.escape("{slot}"), "(?P<slot>.+)")
            out.append((template, re.compile(pat)))
    return out


_TEMPLATE_RE = _compile_templates()


def normalize(text: str) -> str:
    t = " ".join(str(text).lower().split())
    if t.endswith("."):
        t = t[:-1].rstrip()
    return t


def _parse_slot(kind: SlotKind, text: str) -> Target | None:
    m = _SLOT_RE[kind].fullmatch(text)
    if m is None:
        return None
    qual = _QUAL_TO_SIDE[m["qual"]] if m["qual"] else None
    color = m.groupdict().get("color")
    noun = m["noun"]
    if kind == "object":
        cat = _NOUN_TO_CATEGORY[noun]
        return Target("object", OBJECT_NOUNS[cat][0], cat, color, qual)
    if kind == "doorway":
        return Target("doorway", "doorway", "door", color, qual)
    return Target("pathway", noun, None, None, qual)


def parse(text: str) -> Instruction | None:
    """The :class:`Instruction` a string expresses, or None when it is outside the grammar (OOD)."""
    if not isinstance(text, str):
        return None
    t = normalize(text)
    for template, rx in _TEMPLATE_RE:
        m = rx.fullmatch(t)
        if m is None:
            continue
        groups = m.groupdict()
        target = None
        if "slot" in groups:
            target = _parse_slot(SLOT_OF_TEMPLATE[template], groups["slot"])
            if target is None:
                continue
        return Instruction(template, groups.get("side"), target)
    return None


def longest_parsing_prefix(text: str) -> Instruction | None:
    """The instruction a generated text carries: the text itself when it parses, else its longest
    word prefix that parses (e.g. "turn left turn left turn" -> "turn left"), else None. The
    closed-loop stop call and every direction metric read generated text through this rule."""
    words = normalize(text).split()
    for n in range(len(words), 0, -1):
        instr = parse(" ".join(words[:n]))
        if instr is not None:
            return instr
    return None


def is_ood(text: str) -> bool:
    return parse(text) is None


# ----------------------------------------------------------------------------- realisation
def _pick(options: tuple[str, ...], rng: np.random.Generator | None) -> str:
    if rng is None or len(options) == 1 or rng.random() < CANONICAL_PROB:
        return options[0]
    return options[1 + int(rng.integers(len(options) - 1))]


def realize_target(target: Target, rng: np.random.Generator | None = None) -> str:
    if target.kind == "object":
        noun = _pick(OBJECT_NOUNS[target.category], rng)
    elif target.kind == "doorway":
        noun = _pick(DOORWAY_NOUNS, rng)
    else:
        noun = target.noun if target.noun in PATHWAY_NOUNS else PATHWAY_NOUNS[0]
    words = ["the"] + ([target.color] if target.color else []) + [noun]
    if target.qualifier:
        words.append(_pick(QUALIFIERS[target.qualifier], rng))
    return " ".join(words)


def realize(instr: Instruction, rng: np.random.Generator | None = None) -> str:
    """A surface string for ``instr``; ``rng`` picks among lexical variants (canonical when None).

    ``parse(realize(i, rng)) == i`` for every instruction and generator state.
    """
    form = _pick(SURFACES[instr.template], rng)
    if instr.side:
        form = form.replace("{side}", instr.side)
    if instr.target is not None:
        form = form.replace("{slot}", realize_target(instr.target, rng))
    return form


# ----------------------------------------------------------------------------- direction
@dataclass(frozen=True)
class Landmark:
    """Something an object template can refer to, seen from the current pose.

    ``bearing`` (radians, left positive) is the direction of the landmark in the local frame;
    for a pathway it is the direction of the pathway's axis.
    """

    kind: SlotKind
    category: str | None
    bearing: float
    distance: float
    color: str | None = None
    object_id: int = -1


@dataclass
class DirectionContext:
    landmarks: list[Landmark] = field(default_factory=list)
    thresholds: MotionThresholds = field(default_factory=MotionThresholds)


_MOTION_DIRECTION = {"move_forward": "straight", "turn_around": "back", "stop": "stop"}


def resolve_target(target: Target, context: DirectionContext) -> Landmark | None:
    """The landmark a target phrase refers to: category and colour must match; the qualifier picks
    the leftmost / rightmost / most central instance; otherwise the nearest."""
    cands = [
        lm
        for lm in context.landmarks
        if lm.kind == target.kind
        and (target.kind == "pathway" or lm.category == target.category)
        and (target.color is None or lm.color == target.color)
    ]
    if not cands:
        return None
    if target.qualifier == "left":
        return max(cands, key=lambda lm: lm.bearing)
    if target.qualifier == "right":
        return min(cands, key=lambda lm: lm.bearing)
    if target.qualifier == "ahead":
        return min(cands, key=lambda lm: abs(lm.bearing))
    return min(cands, key=lambda lm: lm.distance)


def direction(instr: Instruction, context: DirectionContext | None = None) -> str | None:
    """left / right / straight / back / stop; None for an object template whose target is not
    among the context's landmarks.

    Object templates resolve through the referenced landmark's bearing (``bearing_direction``);
    ``go around`` passes on the side away from the obstacle (straight when it is dead ahead).
    """
    if instr.family == "motion":
        return instr.side or _MOTION_DIRECTION[instr.template]
    ctx = context or DirectionContext()
    lm = resolve_target(instr.target, ctx)
    if lm is None:
        return None
    d = bearing_direction(lm.bearing, ctx.thresholds)
    if instr.template == "go_around" and d in ("left", "right"):
        return "right" if d == "left" else "left"
    return d
