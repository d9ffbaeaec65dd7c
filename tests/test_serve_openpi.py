"""openpi compatibility of ``aqf serve``: openpi's msgpack_numpy rules, bare observations, ``actions``
in the reply, ``GET /healthz``, the ``Authorization: Api-Key`` handshake and text-frame errors.

The default tier talks to the server with a client written here from openpi's published rules
(``openpi_client/msgpack_numpy.py`` and ``websocket_client_policy.py`` of openpi-client 0.1.2); the
``slow`` test runs the real ``openpi-client`` package from the registry in a throwaway venv (it pins
``numpy<2``, so it cannot share this venv)."""

from __future__ import annotations

import functools
import http.client
import json
import subprocess
import venv

import msgpack
import numpy as np
import pytest

from aqf.errors import AQFError
from aqf.serve.client import PolicyClient
from aqf.serve.openpi_compat import IMAGE_KEYS
from aqf.serve.protocol import ServeLimits, packb, unpackb
from aqf.serve.server import PolicyServer, ServerThread, header_token
from test_serve import checkpoint, served, service  # noqa: F401  (the shared small policy and its service)

IMAGE = np.random.default_rng(0).integers(0, 255, (56, 56, 3), dtype=np.uint8)
TOKEN = "s3cret-token"


# ---- openpi's msgpack_numpy, as published (bytes keys; scalars as __npgeneric__)
def _openpi_pack_array(obj):
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in ("V", "O", "c"):
        raise ValueError(f"Unsupported dtype: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _openpi_unpack_array(obj):
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


openpi_packb = functools.partial(msgpack.packb, default=_openpi_pack_array)
openpi_unpackb = functools.partial(msgpack.unpackb, object_hook=_openpi_unpack_array)


class OpenpiStyleClient:
    """What ``openpi_client.WebsocketClientPolicy`` does: header key, metadata first, text = error."""

    def __init__(self, url: str, api_key: str | None = None) -> None:
        from websockets.sync.client import connect

        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        # entered: websockets 17 deprecates a bare connect() (openpi's own client still calls it bare)
        self.ws = connect(url, compression=None, max_size=None, additional_headers=headers).__enter__()
        self.metadata = openpi_unpackb(self.ws.recv(timeout=10))

    def infer(self, obs: dict) -> dict:
        self.ws.send(openpi_packb(obs))
        response = self.ws.recv(timeout=60)
        if isinstance(response, str):
            raise RuntimeError(f"Error in inference server:\n{response}")
        return openpi_unpackb(response)

    def close(self) -> None:
        self.ws.close()


@pytest.fixture(scope="module")
def server(service):  # noqa: F811 (the fixture)
    with ServerThread(PolicyServer(service, port=0, token=TOKEN, limits=ServeLimits(max_message_bytes=2**20))) as st:
        yield st


def _url(st) -> str:
    return f"ws://127.0.0.1:{st.port}"


def _ours(server, **kw) -> dict:
    with PolicyClient(_url(server), token=TOKEN) as c:
        return c.infer(IMAGE, "find the fridge", seed=7, **kw)


def test_arrays_and_scalars_follow_openpi_msgpack_numpy_both_ways():
    msg = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "s": np.float32(1.5), "i": np.int64(3)}
    theirs = openpi_unpackb(packb(msg))  # openpi decodes what we send
    assert np.array_equal(theirs["a"], msg["a"]) and theirs["a"].dtype == np.float32
    assert theirs["s"] == np.float32(1.5) and isinstance(theirs["s"], np.float32)
    ours = unpackb(openpi_packb(msg))  # we decode what openpi sends
    assert np.array_equal(ours["a"], msg["a"]) and ours["i"] == 3 and isinstance(ours["i"], np.int64)
    old = msgpack.packb({"__ndarray__": True, "data": b"\x01\x02", "dtype": "|u1", "shape": [2]})
    assert np.array_equal(unpackb(old), [1, 2])  # str-keyed maps (protocol 1) still decode


def test_openpi_style_observation_gets_the_same_trajectory_as_our_client(server):
    ours = _ours(server, instruction="turn left")
    c = OpenpiStyleClient(_url(server), api_key=TOKEN)
    try:
        assert c.metadata["type"] == "metadata" and c.metadata["horizon"] == 8
        r = c.infer(
            {
                "observation/image": IMAGE,
                "prompt": "find the fridge",
                "instruction": "turn left",
                "seed": 7,
                "observation/state": np.zeros(7, np.float32),
            }
        )
        assert r["actions"].shape == (8, 4) and r["actions"].dtype == np.float32
        assert np.array_equal(r["actions"], ours["trajectory"]) and np.array_equal(r["samples"], ours["samples"])
        assert r["policy_timing"]["infer_ms"] > 0
        # openpi's image conventions: channel-first and float in [0, 1] give the same frame
        chw = c.infer(
            {
                "image": np.transpose(IMAGE, (2, 0, 1)),
                "prompt": "find the fridge",
                "instruction": "turn left",
                "seed": 7,
            }
        )
        flt = c.infer(
            {
                "observation/image": IMAGE.astype(np.float32) / 255.0,
                "prompt": "find the fridge",
                "instruction": "turn left",
                "seed": 7,
            }
        )
        assert np.array_equal(chw["actions"], ours["trajectory"]) and np.array_equal(flt["actions"], ours["trajectory"])
        gen = c.infer({"observation/image": IMAGE, "prompt": "find the fridge", "seed": 7})
        assert gen["generated"] and np.array_equal(gen["actions"], _ours(server)["trajectory"])
    finally:
        c.close()


def test_healthz_answers_200_without_auth(server):
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    conn.request("GET", "/healthz")
    resp = conn.getresponse()
    assert resp.status == 200 and resp.read() == b"OK\n"
    conn.close()


def test_header_key_authorises_a_connection_and_a_wrong_one_is_refused(server):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    for bad in ("Api-Key wrong-token!", "Bearer " + TOKEN, "Api-Key"):
        with pytest.raises(InvalidStatus) as exc:
            connect(_url(server), additional_headers={"Authorization": bad}, open_timeout=10)
        assert exc.value.response.status_code == 401
    c = OpenpiStyleClient(_url(server))  # no key at all: each request is refused like a wrong token
    try:
        with pytest.raises(RuntimeError, match="unauthorised: missing or wrong token"):
            c.infer({"observation/image": IMAGE, "prompt": "find the fridge"})
        r = c.infer({"observation/image": IMAGE, "prompt": "find the fridge", "token": TOKEN, "instruction": "stop"})
        assert r["type"] == "result"  # the message token still works
    finally:
        c.close()
    with PolicyClient(_url(server), token="wrong-token!") as ours:  # our own clients: unchanged
        with pytest.raises(AQFError, match="unauthorised"):
            ours.health()
    assert header_token(None) is None and header_token("Api-Key abc") == "abc"


@pytest.mark.parametrize(
    "obs, message",
    [
        ({"prompt": "find the fridge"}, "has no image"),
        (
            {"observation/cam_high": IMAGE, "prompt": "find the fridge"},
            "unknown observation key(s) 'observation/cam_high'",
        ),
        ({"observation/image": IMAGE}, "'prompt' is required"),
        ({"observation/image": IMAGE, "image": IMAGE, "prompt": "x"}, "has 2 images"),
        ({"observation/image": IMAGE.astype(np.float32) * 2, "prompt": "x"}, "values in [0, 1]"),
        ({"observation/image": IMAGE[..., 0], "prompt": "x"}, "shape (H, W, 3)"),
    ],
)
def test_bad_openpi_observations_get_text_errors_naming_the_accepted_keys(server, obs, message):
    c = OpenpiStyleClient(_url(server), api_key=TOKEN)
    try:
        with pytest.raises(RuntimeError) as exc:
            c.infer(obs)
        assert message in str(exc.value)
        if "image" in message or "key" in message:
            assert all(k in str(exc.value) for k in IMAGE_KEYS)
        assert c.infer({"observation/image": IMAGE, "prompt": "x", "instruction": "stop"})["type"] == "result"
    finally:
        c.close()


def test_openpi_mode_off_refuses_bare_observations(service):  # noqa: F811 (the fixture)
    with ServerThread(PolicyServer(service, port=0, openpi_compat=False)) as st:
        from websockets.sync.client import connect

        with connect(_url(st)) as ws:
            ws.recv(timeout=10)
            ws.send(packb({"observation/image": IMAGE, "prompt": "x"}))
            r = unpackb(ws.recv(timeout=10))
        assert r["type"] == "error" and "unknown message type None" in r["error"] and "openpi mode" in r["error"]


OPENPI_SCRIPT = """
import json, sys
import numpy as np
from openpi_client import websocket_client_policy
policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=int(sys.argv[1]), api_key=sys.argv[2])
image = np.load(sys.argv[3])
r = policy.infer({"observation/image": image, "prompt": "find the fridge", "instruction": "turn left", "seed": 7})
json.dump({"actions": r["actions"].tolist(), "dtype": str(r["actions"].dtype),
           "model": policy.get_server_metadata()["model"]}, open(sys.argv[4], "w"))
"""


@pytest.mark.slow
def test_the_real_openpi_client_gets_the_same_trajectory(server, tmp_path):
    """openpi-client 0.1.2 from the registry in a throwaway venv (needs the package registry)."""
    env_dir = tmp_path / "openpi-venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py = str(env_dir / "bin" / "python")
    # openpi-client 0.1.2 imports typing_extensions without declaring it
    subprocess.run(
        [py, "-m", "pip", "install", "-q", "openpi-client==0.1.2", "typing_extensions"],
        check=True,
        capture_output=True,
        timeout=900,
    )
    np.save(tmp_path / "frame.npy", IMAGE)
    (tmp_path / "client.py").write_text(OPENPI_SCRIPT)
    out = tmp_path / "reply.json"
    run = subprocess.run(
        [py, str(tmp_path / "client.py"), str(server.port), TOKEN, str(tmp_path / "frame.npy"), str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    got = json.loads(out.read_text())
    ours = _ours(server, instruction="turn left")
    assert got["dtype"] == "float32"
    assert np.array_equal(np.asarray(got["actions"], dtype=np.float32), ours["trajectory"])
