"""``aqf serve`` against strangers: authentication before admission, deadlines, per-address caps,
the token check before any decoding, bounded and escaped error texts, no paths before auth, and
``--token-file``."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from aqf.cli import main
from aqf.serve.client import PolicyClient, ServerError
from aqf.serve.protocol import MAX_ERROR_CHARS, ServeLimits, packb, unpackb
from aqf.serve.server import PolicyServer, ServerThread
from test_serve import checkpoint, served, service  # noqa: F401  (the shared small policy and its service)

TOKEN = "s3cret-token"
IMAGE = np.zeros((56, 56, 3), np.uint8)


class _StubService:
    """Metadata and an instant answer: these tests are about connections, not the model."""

    name = "stub"

    def metadata(self, limits, auth_required):
        return {"type": "metadata", "protocol": 2, "auth_required": auth_required}

    def infer(self, req):
        return {"type": "result", "id": req.id, "instruction": req.instruction, "timings": {}}


def _url(st) -> str:
    return f"ws://127.0.0.1:{st.port}"


def _connect(st, **kw):
    from websockets.sync.client import connect

    ws = connect(_url(st), open_timeout=10, **kw).__enter__()
    assert unpackb(ws.recv(timeout=10))["type"] == "metadata"
    return ws


def _closed_with(ws, timeout: float = 10.0):
    from websockets.exceptions import ConnectionClosed

    with pytest.raises(ConnectionClosed) as exc:
        ws.recv(timeout=timeout)
    return exc.value.rcvd


def test_idle_unauthenticated_sockets_cannot_lock_out_a_token_holder():
    limits = ServeLimits(max_clients=16, auth_timeout_s=60.0)
    with ServerThread(PolicyServer(_StubService(), port=0, token=TOKEN, limits=limits)) as st:
        idle = [_connect(st) for _ in range(limits.max_clients)]  # connected, never authenticate
        try:
            assert st.server.stats["pending"] == 16 and st.server.stats["clients"] == 0
            t0 = time.perf_counter()
            with PolicyClient(_url(st), token=TOKEN) as c:
                assert c.infer(IMAGE, "find the bed", instruction="stop")["type"] == "result"
                assert c.health()["clients"] == 1
            assert time.perf_counter() - t0 < 5.0
        finally:
            for ws in idle:
                ws.close()


def test_unauthenticated_connections_are_closed_at_the_deadline_and_may_retry_before_it():
    limits = ServeLimits(auth_timeout_s=0.5)
    with ServerThread(PolicyServer(_StubService(), port=0, token=TOKEN, limits=limits)) as st:
        silent = _connect(st)
        rcvd = _closed_with(silent)
        assert rcvd is not None and rcvd.code == 1008 and "no valid token within 0.5 s" in rcvd.reason
        ws = _connect(st)
        ws.send(packb({"type": "health"}))
        assert "unauthorised" in unpackb(ws.recv(timeout=10))["error"]
        ws.send(packb({"type": "health", "token": TOKEN}))  # a second try, in time
        assert unpackb(ws.recv(timeout=10))["ok"] is True
        time.sleep(0.8)  # past the deadline: admitted now
        ws.send(packb({"type": "health"}))
        assert unpackb(ws.recv(timeout=10))["ok"] is True
        ws.close()


def test_authenticated_idle_connections_time_out_and_full_servers_say_so():
    limits = ServeLimits(idle_timeout_s=0.5, max_clients=1)
    with ServerThread(PolicyServer(_StubService(), port=0, limits=limits)) as st:
        ws = _connect(st)
        from websockets.sync.client import connect

        second = connect(_url(st), open_timeout=10).__enter__()  # beyond max_clients
        rcvd = _closed_with(second)
        assert rcvd.code == 1013 and "server full" in rcvd.reason
        rcvd = _closed_with(ws)
        assert rcvd.code == 1000 and "idle for 0.5 s" in rcvd.reason


def test_per_address_connection_cap():
    limits = ServeLimits(max_connections_per_ip=3)
    with ServerThread(PolicyServer(_StubService(), port=0, limits=limits)) as st:
        from websockets.sync.client import connect

        held = [_connect(st) for _ in range(3)]
        extra = connect(_url(st), open_timeout=10).__enter__()
        rcvd = _closed_with(extra)
        assert rcvd.code == 1013 and "too many connections from your address" in rcvd.reason
        held[0].close()
        time.sleep(0.2)
        again = _connect(st)  # a slot freed
        again.close()
        for ws in held[1:]:
            ws.close()


def test_the_token_is_checked_before_any_image_is_decoded(monkeypatch):
    import aqf.serve.protocol as protocol

    calls = []
    real = protocol.decode_image
    monkeypatch.setattr(protocol, "decode_image", lambda *a, **k: calls.append(1) or real(*a, **k))
    with ServerThread(PolicyServer(_StubService(), port=0, token=TOKEN)) as st:
        ws = _connect(st)
        ws.send(packb({"type": "infer", "image": b"\x89PNG not really", "task": "x"}))
        r = unpackb(ws.recv(timeout=10))
        assert "unauthorised" in r["error"] and calls == []
        ws.send(packb({"type": "infer", "image": b"\x89PNG not really", "task": "x", "token": TOKEN}))
        assert "cannot be decoded" in unpackb(ws.recv(timeout=10))["error"] and calls == [1]
        ws.close()


def test_error_texts_are_bounded_and_escape_control_characters(caplog):
    with ServerThread(PolicyServer(_StubService(), port=0)) as st:
        ws = _connect(st)
        with caplog.at_level(logging.WARNING, logger="aqf.serve"):
            huge = "x" * 100_000 + "\nWARNING forged line"
            ws.send(packb({"type": "health", huge: 1, **{f"f{i}\r\n": i for i in range(50)}}))
            r = unpackb(ws.recv(timeout=10))
            ws.send(packb({"type": "A" * 10_000 + "\n"}))
            r2 = unpackb(ws.recv(timeout=10))
        for err in (r["error"], r2["error"]):
            assert len(err) <= MAX_ERROR_CHARS and "\n" not in err and "\r" not in err
        assert "unknown field(s)" in r["error"] and "more" in r["error"] and "\\r\\n" in r["error"]
        records = [rec.getMessage() for rec in caplog.records if "bad request" in rec.getMessage()]
        assert len(records) == 2 and all(len(m) <= MAX_ERROR_CHARS + 20 and "\n" not in m for m in records)
        ws.close()


def test_metadata_before_auth_carries_no_filesystem_path(service, checkpoint):  # noqa: F811
    with ServerThread(PolicyServer(service, port=0, token=TOKEN)) as st:
        with PolicyClient(_url(st), token="") as c:
            meta = c.metadata
            with pytest.raises(ServerError, match="unauthorised"):
                c.health()
    flat = [str(v) for v in meta.values()]
    assert not any(str(checkpoint.parent.parent) in v or v.startswith("/") for v in flat), meta
    assert meta["checkpoint"] == "run/policy" and meta["auth_required"] is True


def test_token_file_is_read_and_checked_before_the_model_loads(checkpoint, tmp_path, capsys):  # noqa: F811
    missing = tmp_path / "none.txt"
    assert main(["serve", "--checkpoint", str(checkpoint), "--token-file", str(missing)]) == 2
    assert "cannot be read" in capsys.readouterr().err
    empty = tmp_path / "empty.txt"
    empty.write_text("\n")
    assert main(["serve", "--checkpoint", str(checkpoint), "--token-file", str(empty)]) == 2
    assert "on one line" in capsys.readouterr().err
    both = tmp_path / "tok.txt"
    both.write_text(TOKEN + "\n")
    assert main(["serve", "--checkpoint", str(checkpoint), "--token-file", str(both), "--token", TOKEN]) == 2
    assert "not both" in capsys.readouterr().err
    from aqf.serve.commands import resolve_token

    both.chmod(0o600)
    assert resolve_token(None, str(both)) == TOKEN
    assert capsys.readouterr().err == ""  # a private file: no warning
    both.chmod(0o644)
    assert resolve_token(None, str(both)) == TOKEN and "readable by other users" in capsys.readouterr().err
    assert resolve_token(TOKEN, None) == TOKEN and "visible to other users" in capsys.readouterr().err
    short = tmp_path / "short.txt"
    short.write_text("abc")
    assert main(["serve", "--checkpoint", str(checkpoint), "--token-file", str(short), "--host", "0.0.0.0"]) == 2
    assert "at least 8 characters" in capsys.readouterr().err
