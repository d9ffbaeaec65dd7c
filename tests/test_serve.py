"""``aqf serve`` / ``aqf client``: round trip, validation of bad input (the server keeps serving),
the token, bounded queueing, a 500-request loopback load test and remote == in-process."""

import json
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from aqf.cli import main
from aqf.errors import AQFError
from aqf.serve.client import PolicyClient, ServerError
from aqf.serve.protocol import ServeLimits, packb, unpackb
from aqf.serve.server import PolicyServer, ServerThread, check_binding
from small import SERVE_FAST, small_policy_service

RNG = np.random.default_rng(0)
IMAGE = RNG.integers(0, 255, (56, 56, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    return small_policy_service(tmp_path_factory.mktemp("ckpt"))


@pytest.fixture(scope="module")
def checkpoint(served):
    return served[0]


@pytest.fixture(scope="module")
def service(served):
    return served[1]


@pytest.fixture(scope="module")
def server(service):
    # the worker at 1 torch thread, as ``aqf serve`` runs it by default
    limits = ServeLimits(max_message_bytes=2**20)
    with ServerThread(PolicyServer(service, port=0, limits=limits, torch_threads=1)) as st:
        yield st


def _url(st) -> str:
    return f"ws://127.0.0.1:{st.port}"


def test_round_trip_metadata_health_and_inference(server, service):
    from aqf.eval.agents import Observation

    with PolicyClient(_url(server)) as c:
        m = c.metadata
        assert m["protocol"] == 2 and m["interface"] == "action_qformer" and m["horizon"] == 8
        assert m["auth_required"] is False and m["limits"]["max_message_bytes"] == 2**20
        assert m["torch_threads"] == 1  # the worker thread's own count
        h = c.health()
        assert h["ok"] is True and h["queue"] == 0
        r = c.infer(IMAGE, "find the fridge", instruction="turn left", seed=7, request_id="a1")
        assert r["type"] == "result" and r["id"] == "a1" and r["instruction"] == "turn left" and not r["generated"]
        assert r["trajectory"].shape == (8, 4) and r["samples"].shape == (3, 8, 4)
        assert r["trajectory"].dtype == np.float32 and np.array_equal(r["trajectory"], r["samples"][r["chosen"]])
        assert {"vision_encoder", "lm_prefill", "interface", "diffusion_sampling", "server_total"} <= set(r["timings"])
        g = c.infer(IMAGE, "find the fridge", num_samples=5, seed=7)
        assert g["generated"] and g["samples"].shape == (5, 8, 4) and isinstance(g["ood"], bool)
        # the same request twice, and PNG instead of raw pixels, give the same answer
        again = c.infer(IMAGE, "find the fridge", instruction="turn left", seed=7)
        assert np.array_equal(again["samples"], r["samples"])
    with PolicyClient(_url(server), image_encoding="png") as c:
        png = c.infer(IMAGE, "find the fridge", instruction="turn left", seed=7)
        assert np.array_equal(png["samples"], r["samples"])
    # ... and the same as the in-process agent
    service.agent.num_samples = 3
    local = service.agent.act([Observation(IMAGE, "find the fridge", 7, "turn left")])[0]
    assert np.array_equal(local.samples.astype(np.float32), r["samples"])


def _raw(server):
    from websockets.sync.client import connect

    ws = connect(_url(server), max_size=None).__enter__()  # entered: the non-deprecated way
    assert unpackb(ws.recv(timeout=10))["type"] == "metadata"
    return ws


def _ask(ws, payload) -> dict:
    ws.send(payload)
    return unpackb(ws.recv(timeout=30))


@pytest.mark.parametrize(
    "payload, message",
    [
        (b"\xc1\xff\x00garbage", "malformed msgpack"),
        ("a text frame", "binary msgpack frames"),
        (packb([1, 2, 3]), "must be a map"),
        (packb({"type": "dance"}), "unknown message type"),
        (packb({"type": "health", "colour": "red"}), "unknown field(s) for 'health': 'colour'"),
        (packb({"type": "infer", "task": "find the bed"}), "'image' is required"),
        (packb({"type": "infer", "image": IMAGE.astype(np.float32), "task": "x"}), "dtype uint8"),
        (packb({"type": "infer", "image": IMAGE[..., 0], "task": "x"}), "shape (H, W, 3)"),
        (packb({"type": "infer", "image": np.zeros((4, 4, 3), np.uint8), "task": "x"}), "pixels per side"),
        (packb({"type": "infer", "image": b"not a png", "task": "x"}), "cannot be decoded"),
        (packb({"type": "infer", "image": IMAGE}), "'task' is required"),
        (packb({"type": "infer", "image": IMAGE, "task": "x", "num_samples": 0}), "'num_samples' must be an integer"),
        (packb({"type": "infer", "image": IMAGE, "task": "x", "seed": -1}), "'seed' must be an integer"),
        (packb({"type": "infer", "image": IMAGE, "task": 5}), "'task' must be a non-empty string"),
        (
            msgpack.packb(
                {
                    "type": "infer",
                    "task": "x",
                    "image": {"__ndarray__": True, "data": b"\x00" * 10, "dtype": "|u1", "shape": [56, 56, 3]},
                }
            ),
            "malformed array",
        ),
    ],
)
def test_bad_requests_get_an_error_reply_and_the_server_keeps_serving(server, payload, message):
    ws = _raw(server)
    try:
        r = _ask(ws, payload)
        assert r["type"] == "error" and message in r["error"], r
        ok = _ask(ws, packb({"type": "infer", "image": IMAGE, "task": "find the bed", "instruction": "stop"}))
        assert ok["type"] == "result"  # same connection, still served
    finally:
        ws.close()


def test_oversized_message_is_a_clean_disconnect_and_others_go_on(server):
    from websockets.exceptions import ConnectionClosed

    ws = _raw(server)
    big = np.zeros((700, 700, 3), np.uint8)  # 1.47 MB > the fixture's 1 MiB limit
    ws.send(packb({"type": "infer", "image": big, "task": "x"}))
    with pytest.raises(ConnectionClosed) as exc:
        ws.recv(timeout=10)
    assert exc.value.rcvd is not None and exc.value.rcvd.code == 1009
    with PolicyClient(_url(server)) as c:  # the server is fine
        assert c.health()["ok"]


def test_dropped_and_idle_clients_do_not_stop_the_server(server):
    idle = _raw(server)  # connected, never sends
    ws = _raw(server)
    ws.send(packb({"type": "infer", "image": IMAGE, "task": "find the bed"}))
    ws.close()  # gone before its reply
    with PolicyClient(_url(server)) as c:
        assert c.infer(IMAGE, "find the sofa", instruction="stop")["type"] == "result"
    idle.close()


def test_binding_beyond_loopback_needs_a_token_and_requests_must_carry_it(service):
    with pytest.raises(AQFError, match="requires a shared token"):
        check_binding("0.0.0.0", None)
    with pytest.raises(AQFError, match="requires a shared token"):
        PolicyServer(service, host="192.168.1.20")
    check_binding("0.0.0.0", "s3cret-token")
    with pytest.raises(AQFError, match="queue_size must be > 0"):
        ServeLimits(queue_size=0)
    with ServerThread(PolicyServer(service, port=0, token="s3cret-token")) as st:
        with PolicyClient(_url(st), token="") as c:
            assert c.metadata["auth_required"] is True
            with pytest.raises(ServerError, match="unauthorised"):
                c.health()
        with PolicyClient(_url(st), token="wrong-token!") as c:
            with pytest.raises(ServerError, match="unauthorised"):
                c.infer(IMAGE, "find the bed")
        with PolicyClient(_url(st), token="s3cret-token") as c:
            assert c.infer(IMAGE, "find the bed", instruction="stop")["type"] == "result"


class _SlowService:
    """A stand-in model that takes 0.2 s per request (the queue test needs no network weights)."""

    name = "slow"

    def metadata(self, limits, auth_required):
        return {"type": "metadata", "protocol": 1, "auth_required": auth_required}

    def infer(self, req):
        time.sleep(0.2)
        return {"type": "result", "id": req.id, "timings": {}}


def test_a_full_queue_answers_busy_at_once_and_serves_in_order():
    with ServerThread(PolicyServer(_SlowService(), port=0, limits=ServeLimits(queue_size=1))) as st:
        replies, lock = [], threading.Lock()

        def one(i):
            with PolicyClient(_url(st)) as c:
                try:
                    r = c.infer(IMAGE, "find the bed", request_id=i)
                    out = ("ok", r["id"], time.time())
                except ServerError as exc:
                    out = ("busy" if "busy" in str(exc) else "error", i, time.time())
            with lock:
                replies.append(out)

        threads = [threading.Thread(target=one, args=(i,)) for i in range(6)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        kinds = [r[0] for r in replies]
        assert len(replies) == 6 and "error" not in kinds
        assert kinds.count("busy") >= 1 and kinds.count("ok") >= 2  # 1 running + 1 queued at least
        with PolicyClient(_url(st)) as c:
            h = c.health()
            assert h["busy"] == kinds.count("busy") and h["served"] == kinds.count("ok")


def _rss_mb() -> float:
    pages = int(Path("/proc/self/statm").read_text().split()[1])
    import os

    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def test_load_500_requests_from_4_clients_without_errors_or_memory_growth(server):
    errors, counts = [], [0] * 4

    def client(k: int, n: int):
        try:
            with PolicyClient(_url(server)) as c:
                for i in range(n):
                    instr = None if i % 5 == 0 else "turn right"
                    r = c.infer(IMAGE, "find the chair", instruction=instr, num_samples=2, seed=i, request_id=i)
                    assert r["id"] == i and r["trajectory"].shape == (8, 4)
                    counts[k] += 1
        except Exception as exc:  # noqa: BLE001 — collected and asserted below
            errors.append(repr(exc))

    def burst(n: int):
        threads = [threading.Thread(target=client, args=(k, n)) for k in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(300)

    burst(10)  # warm-up: allocator pools, caches
    before = _rss_mb()
    counts[:] = [0] * 4
    burst(125)
    growth = _rss_mb() - before
    assert not errors, errors[:3]
    assert sum(counts) == 500
    assert growth < 80, f"resident memory grew by {growth:.0f} MB over 500 requests"


@pytest.mark.parametrize("mode", ["generated", "given"])
def test_remote_loop_equals_the_in_process_loop(server, checkpoint, tmp_path, capsys, mode):
    import torch

    out = tmp_path / "client.json"
    threads_before = torch.get_num_threads()
    rc = main(
        [
            "client",
            "--url",
            _url(server),
            "--compare-local",
            str(checkpoint),
            "--scenario",
            "door_obstacle",
            "--episodes",
            "2",
            "--max-control-steps",
            "3",
            "--instructions",
            mode,
            "--out",
            str(out),
        ]
        + sum((["--set", o] for o in SERVE_FAST), [])  # the server's evaluation settings
    )
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "identical" in text and "(1 torch threads)" in text
    import json

    res = json.loads(out.read_text())
    c = res["compare_local"]
    assert c["identical"] and c["steps_remote"] >= 2 and c["differing_fields"] == {}
    assert c["torch_threads"] == 1 and torch.get_num_threads() == threads_before  # the server's, then restored


def test_compare_local_ignores_a_bad_thread_count_in_the_metadata(server, checkpoint, tmp_path, capsys, monkeypatch):
    import torch

    # a server whose metadata gives a thread count that is not a positive integer
    monkeypatch.setattr(server.server, "worker_torch_threads", "two")
    out = tmp_path / "client.json"
    args = ["client", "--url", _url(server), "--compare-local", str(checkpoint), "--scenario", "door_obstacle"]
    args += ["--episodes", "1", "--max-control-steps", "2", "--instructions", "given", "--out", str(out)]
    rc = main(args + sum((["--set", o] for o in SERVE_FAST), []))
    text = capsys.readouterr().out
    assert "torch_threads='two', not a positive integer" in text
    assert json.loads(out.read_text())["compare_local"]["torch_threads"] == torch.get_num_threads()
    assert rc in (0, 1)  # the comparison ran; equality at another thread count is not promised


def test_compare_loops_names_the_fields_that_differ_first():
    from types import SimpleNamespace

    from aqf.serve.commands import compare_loops

    def result(samples, instruction="turn left"):
        steps = [
            {"episode_id": "e", "step": 0, "pose": [0.0, 0.0, 0.0], "instruction": "turn left", "samples": [[1.0]]},
            {"episode_id": "e", "step": 1, "pose": [0.1, 0.0, 0.0], "instruction": instruction, "samples": samples},
        ]
        return SimpleNamespace(steps=steps, episodes=[{"success": False, "control_steps": 2}])

    same = compare_loops(result([[0.5, 0.25]]), result([[0.5, 0.25]]))
    assert same["identical"] and same["first_difference"] is None and same["differing_fields"] == {}
    c = compare_loops(result([[0.5, 0.25]]), result([[0.5, 0.251]], "go forward"))
    assert not c["identical"] and c["first_difference"] == 1
    assert set(c["differing_fields"]) == {"samples", "instruction"} and c["differing_fields"]["instruction"] is None
    assert c["differing_fields"]["samples"] == pytest.approx(0.001)


def test_server_worker_sets_its_torch_threads(service):
    import torch

    class Recording:  # the service, noting the torch threads it runs with
        def __init__(self, inner):
            self.inner, self.threads = inner, []

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def infer(self, req):
            self.threads.append(torch.get_num_threads())
            return self.inner.infer(req)

    rec = Recording(service)
    before = torch.get_num_threads()
    with ServerThread(PolicyServer(rec, port=0, torch_threads=1)) as st, PolicyClient(f"ws://127.0.0.1:{st.port}") as c:
        assert c.infer(IMAGE, "find the chair", "turn left")["type"] == "result"
    assert rec.threads == [1]
    assert torch.get_num_threads() == before  # a per-thread setting: this thread keeps its own
    with pytest.raises(AQFError, match="torch_threads must be >= 1"):
        PolicyServer(service, port=0, torch_threads=0)


def test_serve_and_client_refuse_bad_arguments(checkpoint, capsys):
    assert main(["serve", "--checkpoint", str(checkpoint), "--host", "0.0.0.0"]) == 2
    assert "requires a shared token" in capsys.readouterr().err
    assert main(["client", "--url", "http://localhost:1", "--episodes", "1"]) == 2
    assert "must start with ws://" in capsys.readouterr().err
    assert main(["client", "--url", "ws://127.0.0.1:1", "--episodes", "1"]) == 2
    assert "cannot connect" in capsys.readouterr().err


def test_client_imports_without_torch():
    """A robot-side process (``PolicyClient``, ``RemoteAgent``, ``Observation``/``Decision``) needs
    msgpack, numpy, pillow and websockets, not torch."""
    import subprocess
    import sys

    code = (
        "import sys, aqf.serve.client, aqf.model.decision; "
        "bad = [m for m in ('torch', 'transformers', 'aqf.eval.agents') if m in sys.modules]; "
        "sys.exit(f'imported {bad}' if bad else 0)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
