"""``aqf serve``: a websocket server answering msgpack requests with policy inferences.

* One inference worker: requests of all clients are served in arrival order from one bounded queue
  (``limits.queue_size``); a request arriving at a full queue gets a ``busy`` error at once, so a
  burst never piles up unbounded work or memory.
* Health requests are answered without queueing.
* A bad message (malformed msgpack, a text frame, wrong image shape or dtype, unknown fields, ...)
  gets an error reply naming the problem; the connection and the server go on. A message over
  ``limits.max_message_bytes`` is refused by the websocket layer with close code 1009 (a clean
  disconnect). Slow readers are disconnected after ``limits.send_timeout_s``; dropped clients are
  logged and their queued requests skipped.
* It binds to loopback by default. Binding anywhere else needs a shared token (``--token-file``,
  ``--token`` or ``$AQF_SERVE_TOKEN``). A connection authenticates once: with an
  ``Authorization: Api-Key <token>`` header at the handshake (openpi's client does; a wrong one is
  refused with HTTP 401 before the websocket opens) or with ``token`` in a message, which must come
  within ``limits.auth_timeout_s``. Until then it counts only against ``max_pending`` and the
  per-address cap, not ``max_clients``, and its messages get ``unauthorised`` before any field is
  validated or image decoded. Tokens are compared in constant time. Error texts are bounded and
  control characters escaped, in replies and in the log.
* openpi compatibility (on by default, ``openpi_compat``): a message without ``type`` is an openpi
  observation (:mod:`aqf.serve.openpi_compat`), answered with ``actions`` added, and its errors come
  back as text frames, as openpi's client expects. ``GET /healthz`` answers 200 ``OK``.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import hmac
import http
import ipaddress
import logging
import threading
import time

from aqf.errors import AQFError
from aqf.serve.openpi_compat import parse_message
from aqf.serve.protocol import (
    ProtocolError,
    ServeLimits,
    bounded,
    error_reply,
    is_openpi_observation,
    packb,
    unpackb,
)

log = logging.getLogger("aqf.serve")
TOKEN_ENV = "AQF_SERVE_TOKEN"
HEALTH_PATH = "/healthz"
API_KEY_SCHEME = "Api-Key"
UNAUTHORISED = "unauthorised: missing or wrong token"


def header_token(authorization: str | None) -> str | None:
    """The token of an ``Authorization: Api-Key <token>`` header (None when there is no header);
    another scheme is a :class:`ProtocolError`."""
    if authorization is None:
        return None
    scheme, _, value = authorization.strip().partition(" ")
    if scheme != API_KEY_SCHEME or not value.strip():
        raise ProtocolError(f"the Authorization header must read '{API_KEY_SCHEME} <token>'")
    return value.strip()


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_binding(host: str, token: str | None) -> None:
    """Refuses a non-loopback address without a token (anyone on the network could drive the robot)."""
    if not is_loopback(host) and not token:
        raise AQFError(f"binding to '{host}' (not loopback) requires a shared token: pass --token or set ${TOKEN_ENV}")
    if token is not None and len(token) < 8:
        raise AQFError("the token must be at least 8 characters long")


class PolicyServer:
    """``service``: anything with ``metadata(limits, auth_required) -> dict`` and
    ``infer(InferRequest) -> dict`` (:class:`aqf.serve.service.PolicyService`)."""

    def __init__(
        self,
        service,
        host: str = "127.0.0.1",
        port: int = 8000,
        token: str | None = None,
        limits: ServeLimits | None = None,
        torch_threads: int | None = None,
        openpi_compat: bool = True,
    ) -> None:
        check_binding(host, token)
        if torch_threads is not None and torch_threads < 1:
            raise AQFError(f"torch_threads must be >= 1, got {torch_threads}")
        self.service = service
        self.host, self.port = host, int(port)
        self.token = token
        self.openpi_compat = bool(openpi_compat)
        self.limits = limits or ServeLimits()
        self.stats = {"served": 0, "errors": 0, "busy": 0, "clients": 0, "pending": 0, "connections": 0}
        self._per_ip: collections.Counter = collections.Counter()
        self._t0 = time.time()
        # torch runs on this one worker thread; ``torch_threads`` sets that thread's torch threads
        # (a per-thread setting; None: the default): on a 2-core CPU, a worker thread at 2 OpenMP
        # threads served a request in 214-244 ms instead of 60-90 ms at 1 (README).
        init = None if torch_threads is None else (lambda n=int(torch_threads): _set_torch_threads(n))
        self._pool = concurrent.futures.ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="aqf-infer", initializer=init
        )
        self._queue: asyncio.Queue | None = None
        self._server = None
        self.worker_torch_threads: int | None = None  # known once started

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> int:
        """Binds and starts serving; returns the bound port (``port=0`` picks a free one)."""
        from websockets.asyncio.server import serve

        self._queue = asyncio.Queue(maxsize=self.limits.queue_size)
        # the worker thread's own torch threads (a per-thread setting), told to every client so that
        # ``aqf client --compare-local`` runs its in-process loop at the same count
        self.worker_torch_threads = await asyncio.get_running_loop().run_in_executor(self._pool, _get_torch_threads)
        self._worker_task = asyncio.create_task(self._worker())
        self._server = await serve(
            self._handle,
            self.host,
            self.port,
            max_size=self.limits.max_message_bytes,
            max_queue=4,
            ping_interval=20,
            ping_timeout=20,
            open_timeout=10,
            close_timeout=5,
            compression=None,
            process_request=self._process_request,
        )
        self.port = self._server.sockets[0].getsockname()[1]
        log.info(
            "serving %s on ws://%s:%d (auth %s, queue %d)",
            getattr(self.service, "name", "policy"),
            self.host,
            self.port,
            "on" if self.token else "off",
            self.limits.queue_size,
        )
        return self.port

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        self._worker_task.cancel()
        self._pool.shutdown(wait=False, cancel_futures=True)

    async def serve_forever(self) -> None:
        await self.start()
        try:
            await self._server.serve_forever()
        finally:
            await self.stop()

    # ------------------------------------------------------------------ work
    async def _worker(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            fut, req = await self._queue.get()
            if fut.cancelled():  # the client went away while its request waited
                continue
            t0 = time.perf_counter()
            try:
                res = await loop.run_in_executor(self._pool, self.service.infer, req)
                self.stats["served"] += 1
            except Exception as exc:  # a model failure is one error reply, not a dead server
                log.exception("inference failed")
                self.stats["errors"] += 1
                res = error_reply(f"inference failed: {type(exc).__name__}: {exc}", req.id)
            res.setdefault("timings", {})["worker"] = round(time.perf_counter() - t0, 6)
            if not fut.cancelled():
                fut.set_result(res)

    def _token_ok(self, tok) -> bool:
        return isinstance(tok, str) and hmac.compare_digest(tok.encode(), self.token.encode())

    def _authorised(self, msg: dict, connection_authorised: bool) -> bool:
        return not self.token or connection_authorised or self._token_ok(msg.get("token"))

    def _process_request(self, connection, request):
        """Before the websocket opens: ``GET /healthz``, and a wrong ``Authorization`` header refused."""
        if request.path == HEALTH_PATH:
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if not self.token:  # an open server ignores any key a client sends
            return None
        try:
            tok = header_token(request.headers.get("Authorization"))
        except ProtocolError as exc:
            log.warning("refusing %s: %s", connection.remote_address, exc)
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, f"{exc}\n")
        if tok is not None and not self._token_ok(tok):
            log.warning("refusing %s: wrong key in the Authorization header", connection.remote_address)
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, f"{UNAUTHORISED}\n")
        return None

    async def _reply(self, raw, connection_authorised: bool = False) -> tuple[dict, bool, bool]:
        """The reply to one message, whether it is an openpi observation's (whose errors go back as
        text frames), and whether the message was authorised. The token is checked right after the
        msgpack decoding, before any field is validated or image decoded."""
        t0 = time.perf_counter()
        rid = None
        openpi = False
        authorised = connection_authorised
        try:
            msg = unpackb(raw, self.limits.max_message_bytes)
            rid = msg.get("id") if isinstance(msg, dict) and isinstance(msg.get("id"), (int, str)) else None
            openpi = self.openpi_compat and is_openpi_observation(msg)
            if not self._authorised(msg if isinstance(msg, dict) else {}, connection_authorised):
                self.stats["errors"] += 1
                log.warning("unauthorised request refused")
                return error_reply(UNAUTHORISED, rid), openpi, False
            authorised = True
            kind, req = parse_message(msg, self.limits, openpi=self.openpi_compat)
        except ProtocolError as exc:
            self.stats["errors"] += 1
            log.warning("bad request: %s", bounded(str(exc)))
            return error_reply(str(exc), rid), openpi, authorised
        if kind == "health":
            return (
                {
                    "type": "health",
                    "ok": True,
                    "id": rid,
                    "queue": self._queue.qsize(),
                    "uptime_s": round(time.time() - self._t0, 1),
                    **self.stats,
                },
                openpi,
                True,
            )
        fut = asyncio.get_running_loop().create_future()
        try:
            self._queue.put_nowait((fut, req))
        except asyncio.QueueFull:
            self.stats["busy"] += 1
            return (
                error_reply(f"busy: {self.limits.queue_size} requests are already queued; retry later", rid),
                openpi,
                True,
            )
        try:
            res = await fut
        except asyncio.CancelledError:
            fut.cancel()
            raise
        res.setdefault("timings", {})["server_total"] = round(time.perf_counter() - t0, 6)
        if openpi:
            from aqf.serve.openpi_compat import openpi_reply

            res = openpi_reply(res)
        return res, openpi, True

    async def _send(self, ws, obj: dict, openpi: bool = False) -> None:
        """An openpi observation's error goes back as a text frame: openpi's client raises it."""
        frame = f"aqf serve: {obj['error']}" if openpi and obj.get("type") == "error" else packb(obj)
        await asyncio.wait_for(ws.send(frame), self.limits.send_timeout_s)

    async def _handle(self, ws) -> None:
        """One connection: refused at once beyond the per-address cap; an unauthenticated one has
        ``auth_timeout_s`` to send a valid token and counts against ``max_clients`` only from then
        on; an authenticated one is closed after ``idle_timeout_s`` of silence."""
        from websockets.exceptions import ConnectionClosed

        peer = ws.remote_address
        ip = peer[0] if peer else "?"
        lim = self.limits
        if self._per_ip[ip] >= lim.max_connections_per_ip:
            log.warning("refusing %s: %d connections from this address", peer, self._per_ip[ip])
            await ws.close(1013, "too many connections from your address, retry later")
            return
        # a wrong header never gets here (_process_request refuses it); a right one authorises the connection
        authorised = not self.token or (
            ws.request is not None and _header_present(ws.request.headers.get("Authorization"))
        )
        if not authorised and self.stats["pending"] >= lim.max_pending:
            log.warning("refusing %s: %d unauthenticated connections", peer, self.stats["pending"])
            await ws.close(1013, "server busy, retry later")
            return
        if authorised and not self._admit(peer):
            await ws.close(1013, "server full, retry later")
            return
        admitted = authorised
        self._per_ip[ip] += 1
        self.stats["connections"] += 1
        if not admitted:
            self.stats["pending"] += 1
        log.info(
            "client %s connected%s",
            peer,
            "" if not self.token else (" (authorised by header)" if authorised else " (waiting for its token)"),
        )
        loop = asyncio.get_running_loop()
        deadline = loop.time() + lim.auth_timeout_s
        try:
            meta = dict(self.service.metadata(lim, bool(self.token)), torch_threads=self.worker_torch_threads)
            await self._send(ws, meta)
            while True:
                wait = lim.idle_timeout_s if admitted else deadline - loop.time()
                try:
                    raw = await asyncio.wait_for(ws.recv(), max(wait, 0.0))
                except asyncio.TimeoutError:
                    reason = (
                        f"idle for {lim.idle_timeout_s:g} s"
                        if admitted
                        else f"no valid token within {lim.auth_timeout_s:g} s"
                    )
                    log.info("closing %s: %s", peer, reason)
                    await ws.close(1008 if not admitted else 1000, reason)
                    return
                reply, openpi, ok = await self._reply(raw, admitted)
                if ok and not admitted:
                    if not self._admit(peer):
                        await self._send(ws, error_reply("server full, retry later", reply.get("id")), openpi)
                        await ws.close(1013, "server full, retry later")
                        return
                    self.stats["pending"] -= 1
                    admitted = True
                await self._send(ws, reply, openpi)
        except ConnectionClosed as exc:
            log.info(
                "client %s disconnected (%s %s)",
                peer,
                exc.rcvd.code if exc.rcvd else "no close frame",
                bounded(exc.rcvd.reason, 120) if exc.rcvd else "",
            )
        except asyncio.TimeoutError:
            log.warning("client %s too slow to read its reply; disconnecting", peer)
            await ws.close(1008, "reply not read in time")
        finally:
            self._per_ip[ip] -= 1
            if self._per_ip[ip] <= 0:
                del self._per_ip[ip]
            if admitted:
                self.stats["clients"] -= 1
            else:
                self.stats["pending"] -= 1

    def _admit(self, peer) -> bool:
        """Counts an authenticated connection against ``max_clients`` (False: full)."""
        if self.stats["clients"] >= self.limits.max_clients:
            log.warning("refusing %s: %d clients connected", peer, self.stats["clients"])
            return False
        self.stats["clients"] += 1
        return True


def _header_present(authorization: str | None) -> bool:
    try:
        return header_token(authorization) is not None
    except ProtocolError:
        return False


def _set_torch_threads(n: int) -> None:
    import torch

    torch.set_num_threads(n)


def _get_torch_threads() -> int:
    import torch

    return torch.get_num_threads()


class ServerThread:
    """Runs a :class:`PolicyServer` on its own event loop in a background thread (tests, notebooks).

    with ServerThread(PolicyServer(service, port=0)) as st:
        client = PolicyClient(f"ws://127.0.0.1:{st.port}")
    """

    def __init__(self, server: PolicyServer) -> None:
        self.server = server
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="aqf-serve")
        self._error: BaseException | None = None

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self.server.start())
        except BaseException as exc:  # surfaced by start()
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        self._loop.run_forever()

    @property
    def port(self) -> int:
        return self.server.port

    def start(self) -> "ServerThread":
        self._thread.start()
        self._ready.wait(30)
        if self._error is not None:
            raise self._error
        return self

    def stop(self) -> None:
        if self._thread.is_alive():
            asyncio.run_coroutine_threadsafe(self.server.stop(), self._loop).result(10)
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(10)

    def __enter__(self) -> "ServerThread":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


__all__ = ["PolicyServer", "ServerThread", "check_binding", "is_loopback", "header_token", "TOKEN_ENV", "HEALTH_PATH"]
