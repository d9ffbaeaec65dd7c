"""ObjectNav task texts g_t: varied phrasings of "find the {category}", and their inverse."""

from __future__ import annotations

import re

import numpy as np

from aqf.data.grammar import OBJECT_NOUNS, normalize

TASK_FORMS: tuple[str, ...] = (
    "find the {noun}",
    "go to the {noun}",
    "navigate to the {noun}",
    "look for the {noun}",
    "search for the {noun}",
    "find a {noun}",
    "get to the {noun}",
    "head to the {noun}",
)
_NOUN_TO_CATEGORY = {n: c for c, ns in OBJECT_NOUNS.items() for n in ns}
_TASK_RE = [re.compile(re.escape(f).replace(re.escape("{noun}"), "(?P<noun>.+)")) for f in TASK_FORMS]


def task_text(category: str, rng: np.random.Generator | None = None) -> str:
    """A phrasing of the goal ``category``; the canonical "find the {noun}" when ``rng`` is None."""
    nouns = OBJECT_NOUNS[category]
    if rng is None:
        return TASK_FORMS[0].format(noun=nouns[0])
    form = TASK_FORMS[int(rng.integers(len(TASK_FORMS)))]
    noun = nouns[0] if len(nouns) == 1 or rng.random() < 0.7 else nouns[1 + int(rng.integers(len(nouns) - 1))]
    return form.format(noun=noun)


def parse_task(text: str) -> str | None:
    """The goal category a task text names, or None."""
    t = normalize(text)
    for rx in _TASK_RE:
        m = rx.fullmatch(t)
        if m and m["noun"] in _NOUN_TO_CATEGORY:
            return _NOUN_TO_CATEGORY[m["noun"]]
    return None
