"""The rule labeler on hand-built scenes (one per object template), its motion labels, the
chat-completions labeler against a local fake endpoint, task texts and chunk construction."""

import json
import threading
from http.server import BaseHTTPRequestHandler, HTTPServer

import numpy as np
import pytest

from aqf.data.chunks import ActionChunk, chunk_at, chunk_at_time, to_local_frame
from aqf.data.configuration_data import LabelerConfig
from aqf.data.grammar import parse
from aqf.data.labeler import ChatCompletionsLabeler, LabelInput, RuleLabeler
from aqf.data.landmarks import VisibleObject
from aqf.data.tasks import TASK_FORMS, parse_task, task_text
from aqf.sim.domains import sample_visual_params
from aqf.sim.objects import SceneObject, Shape
from aqf.sim.robot import Pose, world_to_local
from aqf.sim.scene import Doorway, Room, SceneSpec


def _box_object(index, category, center, half, color="red"):
    return SceneObject(
        index=index,
        category=category,
        variant=0,
        color=color,
        center=center,
        yaw=0.0,
        size=(2 * half[0], 2 * half[1], 1.0),
        parts=[],
        footprint=[Shape("box", (0.0, 0.0), half)],
    )


@pytest.fixture(scope="module")
def scene():
    """A living room (x 0-5) opening through a doorway at x = 5 onto a corridor (x 5-12)."""
    objects = [
        _box_object(0, "door", (5.0, 0.62), (0.05, 0.1), "oak"),
        _box_object(1, "fridge", (3.5, 0.0), (0.35, 0.35), "white"),
        _box_object(2, "chair", (1.5, -1.5), (0.25, 0.25), "red"),
    ]
    return SceneSpec(
        name="hand-built",
        kind="apartment",
        domain="train",
        seed=0,
        lo=(0.0, -2.0),
        hi=(12.0, 2.0),
        wall_height=2.5,
        rooms=[Room(0, "living", (0.0, -2.0), (5.0, 2.0)), Room(1, "corridor", (5.0, -0.8), (12.0, 0.8))],
        doors=[Doorway(0, (5.0, 0.0), "y", 1.0, (0, 1), object_index=0)],
        walls=[],
        objects=objects,
        visual=sample_visual_params("train", 0, 2),
    )


def _chunk_through(pose: Pose, world_xy: list[tuple[float, float]]) -> ActionChunk:
    """A chunk whose 8 steps visit ``world_xy`` (headings along the path)."""
    pts = np.asarray(world_xy, dtype=float)
    prev = np.vstack([pose.xy[None], pts[:-1]])
    yaw = np.arctan2(pts[:, 1] - prev[:, 1], pts[:, 0] - prev[:, 0])
    a = to_local_frame(pose.as_array(), np.column_stack([pts, yaw])).astype(np.float32)
    return ActionChunk(a, np.ones(8, bool), np.zeros(8, np.float32))


def _seen(scene, pose, ids):
    out = []
    for i in ids:
        o = scene.objects[i]
        loc = world_to_local(pose, np.asarray(o.center)[None])[0]
        out.append(
            VisibleObject(
                i,
                o.category,
                o.color,
                (0, 0, 10, 10),
                500,
                float(np.hypot(*loc)) - 0.3,
                float(np.arctan2(loc[1], loc[0])),
            )
        )
    return out


CASES = {
    # through the doorway into the corridor
    "go_through": (Pose(4.0, 0.0, 0.0), [(4.0 + 0.22 * k, 0.0) for k in range(1, 9)], [0]),
    # along the corridor
    "follow": (Pose(6.5, 0.0, 0.0), [(6.5 + 0.25 * k, 0.0) for k in range(1, 9)], []),
    # straight at the fridge
    "move_towards": (Pose(0.5, 0.1, 0.0), [(0.5 + 0.2 * k, 0.1) for k in range(1, 9)], [1]),
    # bending around the chair
    "go_around": (
        Pose(0.3, -1.5, 0.0),
        [(0.6, -1.42), (0.9, -1.2), (1.2, -0.95), (1.5, -0.9), (1.8, -0.95), (2.1, -1.2), (2.4, -1.42), (2.7, -1.5)],
        [2],
    ),
}


@pytest.mark.parametrize("template", list(CASES))
def test_hand_built_scenes_give_each_object_template(scene, template):
    pose, path, seen = CASES[template]
    # the hand-built paths span the whole 8-step chunk, so the label describes all of it
    lab = RuleLabeler(LabelerConfig(object_prob=1.0, detail_prob=0.0, horizon_steps=None))
    x = LabelInput(_chunk_through(pose, path), pose, "fridge", "find the fridge", _seen(scene, pose, seen), scene)
    for seed in range(5):
        out = lab.label(x, np.random.default_rng(seed))
        assert out.instruction.template == template, out
        assert parse(out.text) == out.instruction and out.direction == "straight"
    # with object templates switched off the same chunk gets its motion template
    motion = RuleLabeler(LabelerConfig(object_prob=0.0, goal_object_prob=0.0, horizon_steps=None)).label(
        x, np.random.default_rng(0)
    )
    assert motion.instruction.family == "motion" and motion.instruction.template in ("move_forward", "veer")


def test_no_object_template_for_sharp_motion_or_without_a_scene(scene):
    pose = Pose(4.0, 0.0, 0.0)
    lab = RuleLabeler(LabelerConfig(object_prob=1.0, horizon_steps=None))
    turn = np.array([[0.0, 0.0, np.cos(a), np.sin(a)] for a in np.linspace(0.4, np.pi, 8)], np.float32)
    x = LabelInput(
        ActionChunk(turn, np.ones(8, bool), np.zeros(8, np.float32)),
        pose,
        "fridge",
        "t",
        _seen(scene, pose, [0]),
        scene,
    )
    assert lab.label(x, np.random.default_rng(0)).instruction.template == "turn_around"
    pose, path, seen = CASES["go_through"]
    x = LabelInput(_chunk_through(pose, path), pose, "fridge", "t")  # imported data: no scene
    assert lab.label(x, np.random.default_rng(0)).instruction.template == "move_forward"


def test_ambiguous_instances_need_a_qualifier(scene):
    """Two visible fridges: the phrase must single the approached one out (side or colour) or not be used."""
    pose, path, _ = CASES["move_towards"]
    twin = _box_object(3, "fridge", (3.2, 1.6), (0.3, 0.3), "white")
    scene2 = SceneSpec(**{**scene.__dict__, "objects": scene.objects + [twin], "_fp": None})
    lab = RuleLabeler(LabelerConfig(object_prob=1.0, detail_prob=0.0))
    x = LabelInput(_chunk_through(pose, path), pose, "fridge", "t", _seen(scene2, pose, [1, 3]), scene2)
    out = lab.label(x, np.random.default_rng(0))
    assert out.instruction.template == "move_towards" and out.instruction.target.qualifier == "right"
    assert out.text.endswith(("on the right", "on your right", "to the right"))


def test_detail_side_prob_decides_side_against_colour_for_an_unambiguous_target(scene):
    """One fridge, straight ahead (the tiny and study presets' setting names its side every time;
    with detail_side_prob 0 the optional detail is its colour; with detail_prob 0 there is none)."""
    pose, path, seen = CASES["move_towards"]
    x = LabelInput(_chunk_through(pose, path), pose, "fridge", "t", _seen(scene, pose, seen), scene)

    def targets(**kw):
        lab = RuleLabeler(LabelerConfig(object_prob=1.0, canonical=True, **kw))
        outs = [lab.label(x, np.random.default_rng(s)) for s in range(30)]
        assert {o.instruction.template for o in outs} == {"move_towards"}
        assert all(parse(o.text) == o.instruction for o in outs)
        return {(o.instruction.target.qualifier, o.instruction.target.color) for o in outs}

    assert targets(detail_prob=1.0, detail_side_prob=1.0) == {("ahead", None)}
    assert targets(detail_prob=1.0, detail_side_prob=0.0) == {(None, "white")}
    assert targets(detail_prob=0.0, detail_side_prob=1.0) == {(None, None)}
    assert targets(detail_prob=1.0, detail_side_prob=0.5) == {("ahead", None), (None, "white")}
    with pytest.raises(Exception, match="detail_side_prob"):
        LabelerConfig(detail_side_prob=1.5)


# ----------------------------------------------------------------------------- chunks
def test_terminal_padding_mask_and_progress():
    poses = np.array([[0.1 * k, 0.0, 0.0] for k in range(31)])  # 31 poses, stride 10 -> 3 real steps
    rem = np.linspace(3.0, 0.0, 31)
    c = chunk_at(poses, 0, stride=10, horizon=8, remaining=rem, start_distance=3.0)
    assert c.mask.tolist() == [True] * 3 + [False] * 5
    np.testing.assert_allclose(c.actions[:3, 0], [1.0, 2.0, 3.0], atol=1e-6)
    np.testing.assert_allclose(c.actions[3:], np.tile(c.actions[2], (5, 1)))  # padding repeats the last pose
    np.testing.assert_allclose(c.progress, [2 / 3, 1 / 3, 0, 0, 0, 0, 0, 0], atol=1e-6)
    assert c.progress_now == pytest.approx(1.0)
    last = chunk_at(poses, 30, stride=10, remaining=rem, start_distance=3.0)
    assert not last.mask.any() and np.allclose(last.actions, [0, 0, 1, 0])


def test_chunk_at_time_matches_index_chunks_and_interpolates():
    rng = np.random.default_rng(0)
    poses = np.cumsum(rng.normal(0, 0.02, (81, 3)), axis=0)
    times = 0.05 * np.arange(81)
    for t0 in (0, 10, 37):
        a = chunk_at(poses, t0, stride=10)
        b = chunk_at_time(times, poses, times[t0], 0.5)
        np.testing.assert_allclose(a.actions, b.actions, atol=1e-6)
        assert (a.mask == b.mask).all()
    mid = chunk_at_time(np.array([0.0, 1.0]), np.array([[0, 0, 0], [1.0, 0, np.pi / 2]]), 0.0, 0.5, horizon=2)
    np.testing.assert_allclose(mid.actions, [[0.5, 0, np.cos(np.pi / 4), np.sin(np.pi / 4)], [1, 0, 0, 1]], atol=1e-6)


def test_task_texts_name_their_category():
    rng = np.random.default_rng(0)
    texts = {task_text("sofa", rng) for _ in range(60)}
    assert len(texts) > len(TASK_FORMS) // 2
    assert all(parse_task(t) == "sofa" for t in texts) and task_text("fridge") == "find the fridge"
    assert parse_task("find the spaceship") is None


# ----------------------------------------------------------------------------- chat-completions labeler
class _FakeChat(BaseHTTPRequestHandler):
    replies: list = []
    bodies: list = []

    def do_POST(self):  # noqa: N802 (http.server API)
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        type(self).bodies.append((self.path, body))
        reply = type(self).replies.pop(0)
        data = json.dumps({"choices": [{"message": {"role": "assistant", "content": reply}}]}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def log_message(self, *a):
        pass


@pytest.fixture()
def chat_server():
    srv = HTTPServer(("127.0.0.1", 0), _FakeChat)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    yield srv
    srv.shutdown()


def test_chat_labeler_uses_parsable_replies_and_falls_back(chat_server):
    _FakeChat.replies[:] = ["Turn left.", "I would suggest heading to the left a bit"]
    _FakeChat.bodies.clear()
    cfg = LabelerConfig(
        kind="openai", endpoint=f"http://127.0.0.1:{chat_server.server_port}/v1", model="m", timeout_s=5
    )
    lab = ChatCompletionsLabeler(cfg)
    pose, path, _ = CASES["follow"]
    x = LabelInput(_chunk_through(pose, path), pose, "fridge", "find the fridge", image=np.zeros((8, 8, 3), np.uint8))
    first = lab.label(x, np.random.default_rng(0))
    assert first.source == "openai" and first.text == "turn left" and first.instruction.template == "turn"
    second = lab.label(x, np.random.default_rng(0))
    assert second.source == "fallback" and parse(second.text) == second.instruction
    path_, body = _FakeChat.bodies[0]
    assert path_ == "/v1/chat/completions" and body["model"] == "m"
    user = body["messages"][1]["content"]
    assert "x=+0.25" in user[0]["text"] and user[1]["image_url"]["url"].startswith("data:image/png;base64,")
    assert "turn around" in body["messages"][0]["content"]
    dead = ChatCompletionsLabeler(
        LabelerConfig(kind="openai", endpoint="http://127.0.0.1:9/v1", model="m", timeout_s=2)
    )
    assert dead.label(x, np.random.default_rng(0)).source == "fallback" and dead.stats["failed"] == 1
    assert lab.stats == {"ok": 1, "unparsable": 1, "failed": 0}


def test_rule_labeler_is_mirror_symmetric():
    """Mirroring a chunk left-right mirrors the motion instruction (same generator state)."""
    from test_semantics_grammar import HAND_BUILT, mirror, unicycle

    lab = RuleLabeler()
    swap = {"left": "right", "right": "left"}
    rng = np.random.default_rng(3)
    chunks = list(HAND_BUILT.values()) + [unicycle(rng.uniform(0, 0.5), rng.uniform(-1.5, 1.5)) for _ in range(50)]
    for a in chunks:
        mk = lambda arr: LabelInput(
            ActionChunk(arr.astype(np.float32), np.ones(8, bool), np.zeros(8, np.float32)),
            Pose(0.0, 0.0, 0.0),
            "chair",
            "find the chair",
        )
        l1 = lab.label(mk(a), np.random.default_rng(7))
        l2 = lab.label(mk(mirror(a)), np.random.default_rng(7))
        assert l1.instruction.template == l2.instruction.template
        assert l2.instruction.side == swap.get(l1.instruction.side, l1.instruction.side)
        assert l2.direction == swap.get(l1.direction, l1.direction)


# ----------------------------------------------------------------------------- labeling version 2 levers
def test_label_describes_only_the_first_horizon_steps(scene):
    """Straight for 2 s, then a hard left: the 4-step label says "move forward", the 8-step one turns."""
    pose = Pose(1.0, 0.0, 0.0)
    path = [(1.25, 0.0), (1.5, 0.0), (1.75, 0.0), (2.0, 0.0), (2.0, 0.25), (2.0, 0.5), (2.0, 0.75), (2.0, 1.0)]
    x = LabelInput(_chunk_through(pose, path), pose, "bed", "find the bed")
    near = RuleLabeler(LabelerConfig(object_prob=0.0, horizon_steps=4)).label(x, np.random.default_rng(0))
    whole = RuleLabeler(LabelerConfig(object_prob=0.0, horizon_steps=None)).label(x, np.random.default_rng(0))
    assert near.instruction.template == "move_forward" and near.direction == "straight"
    assert whole.direction == "left" and whole.instruction.template in ("sharp_turn", "turn", "arc")


def test_a_visible_approached_goal_is_named_even_far_away(scene):
    """The fridge 3 m ahead is approached: with goal_object_prob 1 it is always named (never a motion
    template), and beyond the landmark near field when goal_near_field_m allows it."""
    pose, path, seen = CASES["move_towards"]
    x = LabelInput(_chunk_through(pose, path), pose, "fridge", "find the fridge", _seen(scene, pose, seen), scene)
    lab = RuleLabeler(LabelerConfig(object_prob=0.0, goal_object_prob=1.0, detail_prob=0.0))
    assert {lab.label(x, np.random.default_rng(s)).instruction.template for s in range(20)} == {"move_towards"}
    never = RuleLabeler(LabelerConfig(object_prob=0.0, goal_object_prob=0.0))
    assert {never.label(x, np.random.default_rng(s)).instruction.family for s in range(20)} == {"motion"}
    short = RuleLabeler(LabelerConfig(object_prob=0.0, near_field_m=1.0, goal_near_field_m=None))
    far = RuleLabeler(LabelerConfig(object_prob=0.0, near_field_m=1.0, goal_near_field_m=8.0, detail_prob=0.0))
    assert short.label(x, np.random.default_rng(0)).instruction.family == "motion"
    assert far.label(x, np.random.default_rng(0)).instruction.template == "move_towards"


def test_canonical_phrasing_uses_one_surface_form_per_instruction(scene):
    pose, path, seen = CASES["move_towards"]
    x = LabelInput(_chunk_through(pose, path), pose, "fridge", "t", _seen(scene, pose, seen), scene)
    varied = RuleLabeler(LabelerConfig(canonical=False, detail_prob=0.0))
    canon = RuleLabeler(LabelerConfig(canonical=True, detail_prob=0.0))
    assert len({varied.label(x, np.random.default_rng(s)).text for s in range(40)}) > 1
    texts = {canon.label(x, np.random.default_rng(s)).text for s in range(40)}
    assert texts == {"move towards the fridge"}


def test_stop_is_said_at_the_goal_and_never_short_of_it():
    pose = Pose(0.0, 0.0, 0.0)
    creep = np.array([[0.005 * (k + 1), 0.0, 1.0, 0.0] for k in range(8)], np.float32)  # 4 cm in 4 s
    x = LabelInput(ActionChunk(creep, np.ones(8, bool), np.zeros(8, np.float32)), pose, "bed", "t")
    lab = RuleLabeler(LabelerConfig(object_prob=0.0))
    assert lab.label(x, np.random.default_rng(0)).instruction.template == "stop"  # unknown: by motion
    x.at_goal = False
    assert lab.label(x, np.random.default_rng(0)).instruction.template == "move_forward"  # creeps on
    x.at_goal = True
    assert lab.label(x, np.random.default_rng(0)).instruction.template == "stop"
    moving = np.array([[0.25 * (k + 1), 0.0, 1.0, 0.0] for k in range(8)], np.float32)
    x = LabelInput(ActionChunk(moving, np.ones(8, bool), np.zeros(8, np.float32)), pose, "bed", "t", at_goal=True)
    assert lab.label(x, np.random.default_rng(0)).direction == "stop"
