"""Pretraining tasks read from dataset rows: grounding answers follow the named category and colour,
questions come in both forms, and captions name only clearly visible objects."""

import numpy as np

from aqf.data.grammar import COLORS
from aqf.data.vl_tasks import (
    GROUNDING_ANSWERS,
    MIN_AREA,
    NOTHING,
    caption,
    examples_for_row,
    grounding_answer,
    position_word,
    question_forms,
)


def obj(category, color, bearing_deg, pixels, oid=0):
    return {
        "object_id": oid,
        "category": category,
        "color": color,
        "box": [0, 0, 10, 10],
        "pixels": pixels,
        "distance": 1.0,
        "bearing": float(np.deg2rad(bearing_deg)),
    }


def test_position_words_split_at_fifteen_degrees():
    assert [position_word(np.deg2rad(d)) for d in (40, 15, 0, -15, -16)] == ["left", "ahead", "ahead", "ahead", "right"]


def test_grounding_answer_uses_the_largest_instance_matching_category_and_colour():
    vis = [obj("sofa", "red", 30, 900, 0), obj("sofa", "grey", -30, 2000, 1), obj("chair", "red", 0, 5000, 2)]
    assert grounding_answer(vis, "sofa") == "right"  # the larger (grey) sofa
    assert grounding_answer(vis, "sofa", "red") == "left"
    assert grounding_answer(vis, "sofa", "teal") == "not visible"
    assert grounding_answer(vis, "bed") == "not visible"


def test_examples_for_row_answers_are_consistent_with_the_row():
    area = 224 * 224
    row = {
        "image": None,
        "task": "find the bed",
        "instruction": "turn left",
        "visible_objects": [
            obj("sofa", "red", 30, int(0.05 * area), 0),
            obj("tv", "black", -5, int(0.03 * area), 1),
            obj("plant", "olive", -40, int(0.5 * MIN_AREA * area), 2),
        ],
    }
    rng = np.random.default_rng(0)
    forms, answers = set(), set()
    for _ in range(200):
        cap, ground, instr = examples_for_row(row, rng)
        assert cap.answer == "a sofa on the left, a tv ahead"  # the faint plant is not named
        assert (instr.prompt, instr.answer) == ("find the bed", "turn left")
        words = ground.prompt[len("where is the ") : -1].split()
        color, noun = (words[0], words[1]) if ground.names_color else (None, words[0])
        assert ground.names_color == (len(words) == 2) and (color is None or color in COLORS)
        assert noun != "plant"  # marginally visible: never asked
        assert ground.answer == grounding_answer(row["visible_objects"][:2], noun, color)  # first noun = category
        forms.add(ground.names_color)
        answers.add(ground.answer)
    assert forms == {True, False} and answers <= set(GROUNDING_ANSWERS) and {"left", "ahead", "not visible"} <= answers
    assert caption([]) == NOTHING


def test_question_forms_cover_both_grounding_forms():
    forms = question_forms()
    assert "where is the sofa?" in forms and "where is the red sofa?" in forms
