"""Language-only tasks on simulator frames for the backbone's vision-language pretraining: what a
real VLM would know before navigation training.

* ``caption``: "what do you see?" -> up to three clearly visible objects (at least 1.5% of the
  frame), largest first, each with a coarse
  position ("a fridge ahead, a door on the left, a chair on the right"); "nothing but walls" if none.
* ``grounding``: "where is the sofa?" -> left / right / ahead / not visible (the largest visible
  instance's bearing; within +-15 degrees is ahead).
* ``instruction``: the sample's task text -> its navigation instruction (the main sequence).

Everything is read from a dataset row (``visible_objects``, ``task``, ``instruction``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aqf.data.grammar import OBJECT_NOUNS

GROUNDING_ANSWERS: tuple[str, ...] = ("left", "right", "ahead", "not visible")
AHEAD_DEG = 15.0
CAPTION_QUESTIONS: tuple[str, ...] = ("what do you see?", "describe the view.")
GROUNDING_QUESTION = "where is the {noun}?"
NOTHING = "nothing but walls"
TASK_KINDS: tuple[str, ...] = ("caption", "grounding", "instruction")
MIN_AREA = 0.015            # objects smaller than this share of the frame are too small to be named
VISIBLE_QUESTION_PROB = 0.7  # grounding asks about a (clearly) visible category this often


@dataclass(frozen=True)
class VLExample:
    kind: str                   # caption | grounding | instruction
    prompt: str                 # user text after the image
    answer: str                 # assistant text (the instruction for kind "instruction")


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


def grounding_answer(visible: list[dict], category: str) -> str:
    v = _largest_by_category(visible).get(category)
    return "not visible" if v is None else position_word(v["bearing"])


def clear_objects(row: dict, min_area: float = MIN_AREA) -> tuple[list[dict], set[str]]:
    """Visible objects large enough to name, and the categories only marginally visible."""
    img = row.get("image")
    w, h = img.size if hasattr(img, "size") else (224, 224)
    big = [v for v in row["visible_objects"] if v["pixels"] >= min_area * w * h]
    faint = {v["category"] for v in row["visible_objects"]} - {v["category"] for v in big}
    return big, faint


def examples_for_row(row: dict, rng: np.random.Generator) -> list[VLExample]:
    """One example of each kind for a dataset row. Only objects covering at least ``MIN_AREA`` of
    the frame are named; the grounding category is a clearly visible one with probability
    ``VISIBLE_QUESTION_PROB``, otherwise any category that is not marginally visible."""
    vis, faint = clear_objects(row)
    cats = [c for c in sorted(OBJECT_NOUNS) if c not in faint]
    seen = sorted({v["category"] for v in vis})
    cat = (seen[int(rng.integers(len(seen)))] if seen and rng.random() < VISIBLE_QUESTION_PROB
           else cats[int(rng.integers(len(cats)))])
    q = CAPTION_QUESTIONS[int(rng.integers(len(CAPTION_QUESTIONS)))]
    return [VLExample("caption", q, caption(vis)),
            VLExample("grounding", GROUNDING_QUESTION.format(noun=OBJECT_NOUNS[cat][0]), grounding_answer(vis, cat)),
            VLExample("instruction", row["task"], row["instruction"])]


def question_forms() -> list[str]:
    return list(CAPTION_QUESTIONS) + [GROUNDING_QUESTION.format(noun=ns[0]) for ns in OBJECT_NOUNS.values()]


def answer_vocabulary() -> list[str]:
    out = list(GROUNDING_ANSWERS) + [NOTHING]
    for ns in OBJECT_NOUNS.values():
        out += [f"a {ns[0]} ahead", f"a {ns[0]} on the left", f"a {ns[0]} on the right"]
    return out
