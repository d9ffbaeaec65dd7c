"""The policy server's wire protocol: msgpack messages over a websocket (binary frames).

Numpy arrays travel as maps ``{b"__ndarray__": True, b"data": <bytes>, b"dtype": "<f4", b"shape": [...]}``
and numpy scalars as ``{b"__npgeneric__": True, b"data": <value>, b"dtype": "<f4"}``, with **bytes** keys:
openpi's ``msgpack_numpy`` rules, so an openpi client decodes our replies. Decoding also accepts the
same maps with str keys (what this package sent before protocol 2). Messages:

client -> server
    ``{"type": "health"}``
    ``{"type": "infer", "image": <ndarray HxWx3 uint8 | PNG/JPEG bytes>, "task": "find the fridge",
       "instruction": "turn left" (optional: skips generation), "num_samples": 8 (optional),
       "seed": 0 (optional), "id": <any str/int> (optional, echoed), "token": "..." (when required)}``

server -> client
    ``{"type": "metadata", ...}`` once, on connect (model, interface, horizon, limits, auth_required)
    ``{"type": "health", "ok": true, "queue": n, "served": n, "uptime_s": s}``
    ``{"type": "result", "id", "instruction", "generated", "ood", "trajectory" (H x 4 float32),
       "samples" (N x H x 4 float32), "chosen", "timings" {stage: seconds}}``
    ``{"type": "error", "error": "<what was wrong>", "id": ...}``

A message without ``type`` is an openpi observation (:mod:`aqf.serve.openpi_compat`).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from aqf.errors import AQFError

PROTOCOL_VERSION = 2
IMAGE_FORMATS = ("PNG", "JPEG")


class ProtocolError(AQFError):
    """A message the server (or client) cannot accept; the text is sent back as the error reply."""


MAX_ERROR_CHARS = 800  # an error reply or log line never exceeds this (client input in it is cut shorter)
MAX_NAMES_SHOWN = 4  # unknown field names listed in an error, each cut to NAME_CHARS
NAME_CHARS = 48


def bounded(text: str, limit: int = MAX_ERROR_CHARS) -> str:
    """``text`` with control characters escaped (a field name holding a newline cannot forge a log
    line) and cut to ``limit`` characters."""
    import unicodedata

    out = []
    n = 0
    for ch in str(text):
        piece = ch if unicodedata.category(ch) not in ("Cc", "Cf", "Zl", "Zp") else ch.encode("unicode_escape").decode()
        out.append(piece)
        n += len(piece)
        if n > limit:
            break
    joined = "".join(out)
    return joined if len(joined) <= limit else joined[: limit - 1] + "…"


def names_shown(names) -> str:
    """At most :data:`MAX_NAMES_SHOWN` client-supplied names, each bounded, for an error text."""
    names = [str(k) for k in names]
    shown = ", ".join(f"'{bounded(k, NAME_CHARS)}'" for k in names[:MAX_NAMES_SHOWN])
    return shown + (f" and {len(names) - MAX_NAMES_SHOWN} more" if len(names) > MAX_NAMES_SHOWN else "")


UNSUPPORTED_KINDS = ("V", "O", "c")  # structured, object and complex: refused like openpi does


def _encode(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in UNSUPPORTED_KINDS:
        raise TypeError(f"arrays of dtype {obj.dtype} cannot be sent")
    if isinstance(obj, np.ndarray):
        return {
            b"__ndarray__": True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _field(obj: dict, name: str, keys: str) -> Any:
    return obj[name.encode() if keys == "bytes" else name]


def _decode(obj: dict) -> Any:
    for marker in (b"__ndarray__", "__ndarray__", b"__npgeneric__", "__npgeneric__"):
        if obj.get(marker) is True:
            break
    else:
        return obj
    keys = "bytes" if isinstance(marker, bytes) else "str"
    try:
        dtype = np.dtype(_field(obj, "dtype", keys))
        if dtype.kind in UNSUPPORTED_KINDS:
            raise ValueError(f"dtype {dtype} is not accepted")
        data = _field(obj, "data", keys)
        if "npgeneric" in str(marker):
            return dtype.type(data)
        shape = tuple(int(s) for s in _field(obj, "shape", keys))
        if not isinstance(data, bytes):
            raise ValueError("bad array payload")
        if any(s < 0 for s in shape) or int(np.prod(shape, dtype=np.int64)) * dtype.itemsize != len(data):
            raise ValueError(f"{len(data)} bytes do not hold an array of shape {list(shape)} and dtype {dtype.str}")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        raise ProtocolError(f"malformed array: {exc}") from None


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes, max_bytes: int | None = None) -> Any:
    """Decodes one message; any failure is a :class:`ProtocolError` naming the problem."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError("messages must be binary msgpack frames, got a text frame")
    if max_bytes is not None and len(data) > max_bytes:
        raise ProtocolError(f"message of {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=True)
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types on bad input
        raise ProtocolError(f"malformed msgpack: {type(exc).__name__}: {exc}") from None


@dataclass(frozen=True)
class ServeLimits:
    """What the server accepts. ``queue_size``: inference requests waiting across all clients (a
    request beyond it gets a ``busy`` error at once); ``max_clients``: authenticated connections (an
    unauthenticated one counts only against ``max_pending`` and ``max_connections_per_ip`` until its
    token arrives, within ``auth_timeout_s``)."""

    max_message_bytes: int = 8 * 2**20
    max_image_side: int = 2048
    max_text_chars: int = 256
    max_samples: int = 64
    queue_size: int = 8
    max_clients: int = 16
    send_timeout_s: float = 10.0
    auth_timeout_s: float = 10.0  # an unauthenticated connection must send a valid token by then
    idle_timeout_s: float = 600.0  # an authenticated connection silent this long is closed
    max_connections_per_ip: int = 32  # open connections (authenticated or not) from one address
    max_pending: int = 256  # unauthenticated connections in all

    def __post_init__(self) -> None:
        for k in self.__dataclass_fields__:
            if not getattr(self, k) > 0:
                raise AQFError(f"serve limit {k} must be > 0, got {getattr(self, k)}")

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass
class InferRequest:
    image: np.ndarray  # (H, W, 3) uint8
    task: str
    instruction: str | None = None
    num_samples: int | None = None
    seed: int = 0
    id: Any = None


FIELDS = {
    "health": {"type", "id", "token"},
    "infer": {"type", "id", "token", "image", "task", "instruction", "num_samples", "seed"},
}


def decode_image(value: Any, limits: ServeLimits) -> np.ndarray:
    """A raw (H, W, 3) uint8 array, or PNG / JPEG bytes decoded to one."""
    if isinstance(value, (bytes, bytearray)):
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(io.BytesIO(value)) as im:
                if im.format not in IMAGE_FORMATS:
                    raise ProtocolError(f"image bytes must be PNG or JPEG, got {im.format}")
                if max(im.size) > limits.max_image_side:
                    raise ProtocolError(
                        f"image of {im.size[0]}x{im.size[1]} exceeds the limit of "
                        f"{limits.max_image_side} pixels per side"
                    )
                arr = np.asarray(im.convert("RGB"))
        except ProtocolError:
            raise
        except (UnidentifiedImageError, OSError, ValueError) as exc:
            raise ProtocolError(f"image bytes cannot be decoded as PNG or JPEG ({exc})") from None
        return arr
    if not isinstance(value, np.ndarray):
        raise ProtocolError(f"'image' must be a uint8 array (H, W, 3) or PNG/JPEG bytes, got {type(value).__name__}")
    if value.dtype != np.uint8:
        raise ProtocolError(f"'image' array must have dtype uint8, got {value.dtype}")
    if value.ndim != 3 or value.shape[2] != 3:
        raise ProtocolError(f"'image' array must have shape (H, W, 3), got {list(value.shape)}")
    if min(value.shape[:2]) < 8 or max(value.shape[:2]) > limits.max_image_side:
        raise ProtocolError(
            f"'image' of {value.shape[1]}x{value.shape[0]} is outside 8..{limits.max_image_side} pixels per side"
        )
    return value


def request_text(msg: dict, key: str, limits: ServeLimits, required: bool) -> str | None:
    v = msg.get(key)
    if v is None:
        if required:
            raise ProtocolError(f"'{key}' is required")
        return None
    if not isinstance(v, str) or not v.strip():
        raise ProtocolError(f"'{key}' must be a non-empty string")
    if len(v) > limits.max_text_chars:
        raise ProtocolError(f"'{key}' is longer than {limits.max_text_chars} characters")
    from aqf.text_rules import SpecialTokenError, check_plain_text

    try:
        return check_plain_text(v, f"'{key}'")
    except SpecialTokenError as exc:
        raise ProtocolError(str(exc)) from None


def request_int(msg: dict, key: str, lo: int, hi: int) -> int | None:
    v = msg.get(key)
    if v is None:
        return None
    if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
        raise ProtocolError(f"'{key}' must be an integer in [{lo}, {hi}], got {v!r}")
    return v


def is_openpi_observation(msg: Any) -> bool:
    """A map without ``type``: what an openpi client sends (see :mod:`aqf.serve.openpi_compat`)."""
    return isinstance(msg, dict) and "type" not in msg


def check_id_and_token(msg: dict) -> None:
    rid = msg.get("id")
    if (
        rid is not None
        and not (isinstance(rid, int) and not isinstance(rid, bool))
        and not (isinstance(rid, str) and len(rid) <= 128)
    ):
        raise ProtocolError("'id' must be an integer or a string of at most 128 characters")
    if "token" in msg and not isinstance(msg["token"], str):
        raise ProtocolError("'token' must be a string")


def parse_request(msg: Any, limits: ServeLimits, openpi: bool = False) -> tuple[str, InferRequest | None]:
    """Validates a decoded message of our protocol: ``("health", None)`` or ``("infer", InferRequest)``.
    ``openpi``: the server also reads openpi observations (they go through
    :func:`aqf.serve.openpi_compat.parse_message`); only the error text depends on it here."""
    if not isinstance(msg, dict):
        raise ProtocolError(f"a message must be a map, got {type(msg).__name__}")
    kind = msg.get("type")
    if kind not in FIELDS:
        hint = "" if openpi or "type" in msg else " (openpi-style observations need the server's openpi mode)"
        raise ProtocolError(
            f"unknown message type {bounded(repr(kind), NAME_CHARS)} "
            f"(expected one of {', '.join(sorted(FIELDS))}){hint}"
        )
    unknown = sorted(str(k) for k in msg if k not in FIELDS[kind])
    if unknown:
        raise ProtocolError(f"unknown field(s) for '{kind}': {names_shown(unknown)}")
    check_id_and_token(msg)
    if kind == "health":
        return kind, None
    if "image" not in msg:
        raise ProtocolError("'image' is required")
    req = InferRequest(
        image=decode_image(msg["image"], limits),
        task=request_text(msg, "task", limits, True),
        instruction=request_text(msg, "instruction", limits, False),
        num_samples=request_int(msg, "num_samples", 1, limits.max_samples),
        seed=request_int(msg, "seed", 0, 2**63 - 1) or 0,
        id=msg.get("id"),
    )
    return kind, req


def error_reply(text: str, request_id: Any = None) -> dict:
    return {"type": "error", "error": bounded(text), "id": request_id}


__all__ = [
    "PROTOCOL_VERSION",
    "ProtocolError",
    "bounded",
    "names_shown",
    "ServeLimits",
    "InferRequest",
    "packb",
    "unpackb",
    "parse_request",
    "decode_image",
    "error_reply",
    "FIELDS",
    "check_id_and_token",
    "is_openpi_observation",
    "request_text",
    "request_int",
]
