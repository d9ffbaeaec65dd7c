"""The client side: :class:`PolicyClient` (one blocking websocket connection to ``aqf serve``) and
:class:`RemoteAgent` (an :class:`aqf.eval.agents.Agent` that asks the server, so the closed-loop
runner can drive the simulator through it exactly as it drives an in-process policy).

    with PolicyClient("ws://127.0.0.1:8000") as c:
        r = c.infer(rgb, "find the fridge", seed=0)
        r["instruction"], r["trajectory"]          # "turn left", (8, 4) float32
"""

from __future__ import annotations

import contextlib
import io
import os
from typing import Any

import numpy as np

from aqf.data.grammar import parse
from aqf.errors import AQFError
from aqf.model.decision import Decision, Observation
from aqf.serve.protocol import ProtocolError, packb, unpackb


class ServerError(AQFError):
    """The server answered with an error reply (the text is the server's)."""


class PolicyClient:
    """``url``: ``ws://host:port``; ``token``: the shared token (default ``$AQF_SERVE_TOKEN``);
    ``image_encoding``: ``raw`` (lossless uint8 array) or ``png`` / ``jpeg`` (smaller messages)."""

    def __init__(
        self,
        url: str,
        token: str | None = None,
        timeout_s: float = 60.0,
        image_encoding: str = "raw",
        max_message_bytes: int = 64 * 2**20,
    ) -> None:
        from websockets.sync.client import connect

        if image_encoding not in ("raw", "png", "jpeg"):
            raise AQFError(f"image_encoding must be raw, png or jpeg, got '{image_encoding}'")
        if not url.startswith(("ws://", "wss://")):
            raise AQFError(f"server url '{url}' must start with ws:// or wss://")
        self.url = url
        self.token = token if token is not None else os.environ.get("AQF_SERVE_TOKEN")
        self.timeout_s = timeout_s
        self.image_encoding = image_encoding
        self._stack = contextlib.ExitStack()
        try:
            self._ws = self._stack.enter_context(
                connect(url, open_timeout=timeout_s, max_size=max_message_bytes, compression=None)
            )
        except (OSError, TimeoutError) as exc:
            raise AQFError(f"cannot connect to the policy server at {url}: {exc}") from None
        except Exception as exc:  # handshake refused (e.g. server full): a websockets InvalidHandshake
            raise AQFError(f"the policy server at {url} refused the connection: {exc}") from None
        self.metadata = self._recv()
        if self.metadata.get("type") != "metadata":
            raise ProtocolError(f"expected a metadata message first, got {self.metadata.get('type')!r}")

    def _recv(self) -> dict:
        from websockets.exceptions import ConnectionClosed

        try:
            msg = unpackb(self._ws.recv(timeout=self.timeout_s))
        except TimeoutError:
            raise AQFError(f"no reply from {self.url} within {self.timeout_s} s") from None
        except ConnectionClosed as exc:
            raise AQFError(f"the policy server closed the connection ({exc})") from None
        if not isinstance(msg, dict):
            raise ProtocolError("the server sent a message that is not a map")
        return msg

    def request(self, msg: dict) -> dict:
        """Sends one message and returns the reply; an error reply raises :class:`ServerError`."""
        if self.token and "token" not in msg:
            msg = {**msg, "token": self.token}
        self._ws.send(packb(msg))
        reply = self._recv()
        if reply.get("type") == "error":
            raise ServerError(f"server error: {reply.get('error')}")
        return reply

    def health(self) -> dict:
        return self.request({"type": "health"})

    def _image(self, rgb: np.ndarray) -> Any:
        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        if self.image_encoding == "raw":
            return rgb
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(rgb).save(
            buf, format=self.image_encoding.upper(), **({"quality": 95} if self.image_encoding == "jpeg" else {})
        )
        return buf.getvalue()

    def infer(
        self,
        rgb: np.ndarray,
        task: str,
        instruction: str | None = None,
        num_samples: int | None = None,
        seed: int = 0,
        request_id: Any = None,
    ) -> dict:
        msg = {"type": "infer", "image": self._image(rgb), "task": task, "seed": int(seed)}
        for k, v in (("instruction", instruction), ("num_samples", num_samples), ("id", request_id)):
            if v is not None:
                msg[k] = v
        return self.request(msg)

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RemoteAgent:
    """An agent whose decisions come from the policy server, one request per observation."""

    def __init__(self, client: PolicyClient, num_samples: int | None = None) -> None:
        self.client = client
        self.num_samples = num_samples
        self.name = f"remote:{client.metadata.get('model', 'policy')}"
        self.timings: list[dict] = []

    def act(self, observations: list[Observation]) -> list[Decision]:
        out = []
        for o in observations:
            r = self.client.infer(o.rgb, o.task, o.instruction, self.num_samples, int(o.seed))
            self.timings.append(r.get("timings", {}))
            samples = np.asarray(r["samples"], dtype=np.float64)
            out.append(
                Decision(
                    r["instruction"],
                    bool(r["generated"]),
                    bool(r["ood"]),
                    parse(r["instruction"]),
                    samples,
                    int(r["chosen"]),
                    dict(r.get("timings", {})),
                )
            )
        return out


__all__ = ["PolicyClient", "RemoteAgent", "ServerError"]
