"""Language-only tasks on simulator frames for the backbone's vision-language pretraining: what a
real VLM would know before navigation training.

* ``caption``: "what do you see?" -> up to three clearly visible objects (at least 1.5% of the
  frame), largest first, each with a coarse
  position ("a fridge ahead, a door on the left, a chair on the right"); "nothing but walls" if none.
* ``grounding``: "where is the sofa?" or, half of the time, "where is the red sofa?" (the noun
  phrases of the instruction grammar) -> left / right / ahead / not visible (the bearing of the largest
  visible instance that matches category and, when named, colour; within +-15 degrees is ahead).
* ``instruction``: the sample's task text -> its navigation instruction (the main sequence).

Everything is read from a dataset row (``visible_objects``, ``task``, ``instruction``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aqf.data.grammar import COLORS, OBJECT_NOUNS

GROUNDING_ANSWERS: tuple[str, ...] = ("left", "right", "ahead", "not visible")
AHEAD_DEG = 15.0
CAPTION_QUESTIONS: tuple[str, ...] = ("what do you see?", "describe the view.")
GROUNDING_QUESTION = "where is the {noun}?"
GROUNDING_COLOR_QUESTION = "where is the {color} {noun}?"
NOTHING = "nothing but walls"
TASK_KINDS: tuple[str, ...] = ("caption", "grounding", "instruction")
MIN_AREA = 0.015  # objects smaller than this share of the frame are too small to be named
VISIBLE_QUESTION_PROB = 0.7  # grounding asks about a (clearly) visible category this often
COLOR_QUESTION_PROB = 0.5  # ... and names the colour this often


@dataclass(frozen=True)
class VLExample:
    kind: str  # caption | grounding | instruction
    prompt: str  # user text after the image
    answer: str  # assistant text (the instruction for kind "instruction")
    names_color: bool = False  # a grounding question that names the object's colour


def position_word(bearing_rad: float) -> str:
    deg = float(np.rad2deg(bearing_rad))
    if abs(deg) <= AHEAD_DEG:
        return "ahead"
    return "left" if deg > 0 else "right"


def _largest_by_category(visible: list[dict]) -> dict[str, dict]:
    best: dict[str, dict] = {}
    for v in visible:
        if v["category"] not in best or v["pixels"] > best[v["category"]]["pixels"]:
            best[v["category"]] = v
    return best


def caption(visible: list[dict], k: int = 3) -> str:
    objs = sorted(_largest_by_category(visible).values(), key=lambda v: -v["pixels"])[:k]
    if not objs:
        return NOTHING
    parts = []
    for v in objs:
        where = position_word(v["bearing"])
        parts.append(f"a {OBJECT_NOUNS[v['category']][0]} {'ahead' if where == 'ahead' else 'on the ' + where}")
    return ", ".join(parts)


def grounding_answer(visible: list[dict], category: str, color: str | None = None) -> str:
    match = [v for v in visible if v["category"] == category and (color is None or v["color"] == color)]
    return "not visible" if not match else position_word(max(match, key=lambda v: v["pixels"])["bearing"])


def clear_objects(row: dict, min_area: float = MIN_AREA) -> tuple[list[dict], set[str]]:
    """Visible objects large enough to name, and the categories only marginally visible."""
    img = row.get("image")
    w, h = img.size if hasattr(img, "size") else (224, 224)
    big = [v for v in row["visible_objects"] if v["pixels"] >= min_area * w * h]
    faint = {v["category"] for v in row["visible_objects"]} - {v["category"] for v in big}
    return big, faint


def examples_for_row(row: dict, rng: np.random.Generator) -> list[VLExample]:
    """One example of each kind for a dataset row. Only objects covering at least ``MIN_AREA`` of
    the frame are named. The grounding question is about a clearly visible object with probability
    ``VISIBLE_QUESTION_PROB``, otherwise about any category that is not marginally visible; it names
    the colour (the object's, or a random one for the other questions) with probability
    ``COLOR_QUESTION_PROB``."""
    vis, faint = clear_objects(row)
    cats = [c for c in sorted(OBJECT_NOUNS) if c not in faint]
    if vis and rng.random() < VISIBLE_QUESTION_PROB:
        obj = vis[int(rng.integers(len(vis)))]
        cat, color = obj["category"], obj["color"]
    else:
        cat, color = cats[int(rng.integers(len(cats)))], COLORS[int(rng.integers(len(COLORS)))]
    noun = OBJECT_NOUNS[cat][0]
    if rng.random() < COLOR_QUESTION_PROB:
        question = GROUNDING_COLOR_QUESTION.format(color=color, noun=noun)
    else:
        question, color = GROUNDING_QUESTION.format(noun=noun), None
    q = CAPTION_QUESTIONS[int(rng.integers(len(CAPTION_QUESTIONS)))]
    return [
        VLExample("caption", q, caption(vis)),
        VLExample("grounding", question, grounding_answer(vis, cat, color), names_color=color is not None),
        VLExample("instruction", row["task"], row["instruction"]),
    ]


def question_forms() -> list[str]:
    return (
        list(CAPTION_QUESTIONS)
        + [GROUNDING_QUESTION.format(noun=ns[0]) for ns in OBJECT_NOUNS.values()]
        + [GROUNDING_COLOR_QUESTION.format(color=c, noun=ns[0]) for c in COLORS for ns in OBJECT_NOUNS.values()]
    )


def answer_vocabulary() -> list[str]:
    out = list(GROUNDING_ANSWERS) + [NOTHING]
    for ns in OBJECT_NOUNS.values():
        out += [f"a {ns[0]} ahead", f"a {ns[0]} on the left", f"a {ns[0]} on the right"]
    return out
