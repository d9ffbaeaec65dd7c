"""Motion semantics of hand-built chunks, left/right mirror symmetry, and the instruction grammar."""

import numpy as np
import pytest

from aqf.data.chunks import to_local_frame
from aqf.data.grammar import (
    TEMPLATES,
    DirectionContext,
    Instruction,
    Landmark,
    direction,
    doorway_target,
    object_target,
    parse,
    pathway_target,
    realize,
)
from aqf.data.semantics import MOTION_TEMPLATES, SIDED_TEMPLATES, motion_semantics, trajectory_direction

DT, V, W = 0.5, 0.5, np.deg2rad(90.0)  # chunk step, robot max speed, max turn rate


def unicycle(v: float, w: float, steps: int = 8, sub: int = 10, turn_first: float = 0.0) -> np.ndarray:
    """(steps, 4) chunk of a unicycle with constant (v, w), optionally after an in-place turn."""
    x = y = yaw = 0.0
    out = []
    h = DT / sub
    remaining_turn = turn_first
    for _ in range(steps):
        for _ in range(sub):
            if abs(remaining_turn) > 1e-9:
                dyaw = np.clip(remaining_turn, -W * h, W * h)
                yaw += dyaw
                remaining_turn -= dyaw
                continue
            x += v * h * np.cos(yaw + 0.5 * w * h)
            y += v * h * np.sin(yaw + 0.5 * w * h)
            yaw += w * h
        out.append([x, y, np.cos(yaw), np.sin(yaw)])
    return np.asarray(out)


def mirror(a: np.ndarray) -> np.ndarray:
    return a * np.array([1.0, -1.0, 1.0, -1.0])


HAND_BUILT = {
    "move_forward": unicycle(V, 0.0),
    "stop": np.tile([0.0, 0.0, 1.0, 0.0], (8, 1)),
    "turn_around": unicycle(0.0, W),  # 180 degrees in place within 2 s
    "veer": unicycle(V, np.deg2rad(4.0)),  # 16 degrees over 4 s
    "turn": unicycle(V, 0.0, turn_first=np.deg2rad(50.0)),  # a 50 degree turn, then straight
    "sharp_turn": unicycle(V, 0.0, turn_first=np.deg2rad(95.0)),
    "arc": unicycle(V, np.deg2rad(22.0)),  # 88 degrees spread over 8 steps
}


@pytest.mark.parametrize("template", list(HAND_BUILT))
def test_hand_built_chunks_map_to_their_template(template):
    sem = motion_semantics(HAND_BUILT[template])
    assert sem.template == template
    if template in SIDED_TEMPLATES:
        assert sem.side == "left" and sem.direction == "left"


def test_expected_directions_and_backward_motion():
    assert trajectory_direction(HAND_BUILT["move_forward"]) == "straight"
    assert trajectory_direction(HAND_BUILT["stop"]) == "stop"
    assert trajectory_direction(HAND_BUILT["turn_around"]) == "back"
    back = np.array([[-0.1 * k, 0.0, 1.0, 0.0] for k in range(1, 9)])  # ends 0.8 m behind
    assert motion_semantics(back).template == "turn_around"
    assert motion_semantics(HAND_BUILT["arc"], mask=np.zeros(8, bool)).template == "stop"  # nothing valid


@pytest.mark.parametrize("template", [t for t in HAND_BUILT if t in SIDED_TEMPLATES])
def test_mirrored_chunks_turn_the_other_way(template):
    sem = motion_semantics(mirror(HAND_BUILT[template]))
    assert sem.template == template and sem.side == "right" and sem.direction == "right"


def test_mirror_symmetry_on_random_chunks():
    rng = np.random.default_rng(0)
    for _ in range(300):
        a = unicycle(
            rng.uniform(0, V), rng.uniform(-W, W), turn_first=rng.uniform(-np.pi, np.pi) * (rng.random() < 0.4)
        )
        mask = np.arange(8) < rng.integers(1, 9)
        s, m = motion_semantics(a, mask), motion_semantics(mirror(a), mask)
        assert s.template == m.template
        swap = {"left": "right", "right": "left"}
        assert m.direction == swap.get(s.direction, s.direction)


def test_local_frame_against_hand_computed_rotations():
    origin = np.array([2.0, 1.0, np.pi / 2])  # facing +y
    world = np.array(
        [
            [2.0, 3.0, np.pi / 2],  # 2 m ahead
            [1.0, 1.0, np.pi],  # 1 m to the left, turned left by 90 degrees
            [3.0, 1.0, 0.0],
        ]
    )  # 1 m to the right, turned right by 90 degrees
    local = to_local_frame(origin, world)
    np.testing.assert_allclose(local, [[2, 0, 1, 0], [0, 1, 0, 1], [0, -1, 0, -1]], atol=1e-12)
    # a generic rotation: origin yaw 30 degrees, point at world offset (1, 0)
    th = np.deg2rad(30)
    got = to_local_frame([0, 0, th], [[1.0, 0.0, th + 0.2]])[0]
    np.testing.assert_allclose(got, [np.cos(th), -np.sin(th), np.cos(0.2), np.sin(0.2)], atol=1e-12)


# ----------------------------------------------------------------------------- grammar
def all_instructions():
    out = []
    for t in TEMPLATES:
        if t in SIDED_TEMPLATES:
            out += [Instruction(t, s) for s in ("left", "right")]
        elif t in MOTION_TEMPLATES:
            out.append(Instruction(t))
    for cat in ("chair", "fridge", "sofa", "door"):
        for q in (None, "left", "right", "ahead"):
            out.append(Instruction("move_towards", None, object_target(cat, None, q)))
            out.append(Instruction("go_around", None, object_target(cat, "red", q)))
    out += [Instruction("follow", None, pathway_target(n, q)) for n in ("hallway", "corridor") for q in (None, "left")]
    out += [Instruction("go_through", None, doorway_target(q)) for q in (None, "right", "ahead")]
    return out


def test_realize_parse_round_trip_with_lexical_variety():
    rng = np.random.default_rng(1)
    for instr in all_instructions():
        texts = {realize(instr, rng) for _ in range(20)}
        assert all(parse(t) == instr for t in texts), (instr, texts)
        assert parse(realize(instr)) == instr
    assert (
        len({realize(Instruction("move_towards", None, object_target("sofa", None, "left")), rng) for _ in range(40)})
        > 3
    )


@pytest.mark.parametrize(
    "text",
    [
        "go to the kitchen and then find the fridge",
        "turn left at the table",
        "move towards fridge",
        "please turn left",
        "turn left now",
        "veer slightly",
        "make a sharp turn",
        "arc",
        "move towards the spaceship",
        "follow the chair",
        "go through the fridge",
        "stop stop",
        "turn around and stop",
        "",
        "   ",
        "move forward <|im_end|>",
        "turn leftt",
        "go around the red",
        "move towards the chair on the top",
    ],
)
def test_free_form_or_perturbed_text_is_ood(text):
    assert parse(text) is None


def test_parse_normalises_case_space_and_period():
    assert parse("  Move   Towards the Fridge. ") == Instruction("move_towards", None, object_target("fridge"))
    assert parse("make a sharp right turn") == Instruction("sharp_turn", "right")
    assert parse("go forward") == Instruction("move_forward")
    assert parse("head towards the couch") == Instruction("move_towards", None, object_target("sofa"))


def test_object_directions_resolve_through_bearings():
    lms = [
        Landmark("object", "chair", np.deg2rad(40), 2.0, "red", 1),
        Landmark("object", "chair", np.deg2rad(-35), 1.5, "white", 2),
        Landmark("object", "fridge", np.deg2rad(3), 3.0, "grey", 3),
        Landmark("doorway", "door", np.deg2rad(-25), 2.5, "oak", 4),
        Landmark("pathway", None, 0.0, 0.0),
    ]
    ctx = DirectionContext(lms)
    mt = lambda cat, color=None, q=None: Instruction("move_towards", None, object_target(cat, color, q))  # noqa: E731
    assert direction(mt("chair", q="left"), ctx) == "left"
    assert direction(mt("chair", q="right"), ctx) == "right"
    assert direction(mt("chair"), ctx) == "right"  # nearest instance
    assert direction(mt("chair", color="red"), ctx) == "left"
    assert direction(mt("fridge"), ctx) == "straight"
    assert direction(mt("tv"), ctx) is None  # not in view: unresolvable
    assert direction(Instruction("go_through", None, doorway_target()), ctx) == "right"
    assert direction(Instruction("follow", None, pathway_target()), ctx) == "straight"
    # go around passes on the side away from the obstacle
    assert direction(Instruction("go_around", None, object_target("chair", "red")), ctx) == "right"
    assert direction(Instruction("turn_around"), ctx) == "back"
    assert direction(Instruction("stop")) == "stop"
