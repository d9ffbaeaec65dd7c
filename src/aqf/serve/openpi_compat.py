"""openpi compatibility: an openpi client (``openpi_client.WebsocketClientPolicy``) talks to ``aqf serve``.

openpi's client sends a bare observation dict (no ``type`` field), packed with ``msgpack_numpy``
(bytes-keyed array maps, which :mod:`aqf.serve.protocol` reads and writes), and reads ``actions``
from the reply. It sends its key as an ``Authorization: Api-Key <key>`` header at the handshake and
treats a text frame as an error. How an observation maps onto our request:

================================================  ======================================================
openpi key                                        ours
================================================  ======================================================
``observation/image`` (or ``image``,              the camera frame: (H, W, 3) or (3, H, W); uint8, or
``observation/exterior_image_1_left``), one       float in [0, 1] (scaled by 255, as openpi's own input
of them                                           transforms do); PNG/JPEG bytes are accepted too
``prompt``                                        ``task`` (e.g. "find the fridge")
``instruction``                                   a given instruction (skips generation), optional
``num_samples``, ``seed``, ``id``, ``token``      as in our ``infer`` message, optional
``observation/state``, ``state``,                 accepted and ignored: the policy sees one camera
``observation/joint_position``,                   frame and the text, no proprioception or second view
``observation/gripper_position``,
``observation/wrist_image``,
``observation/wrist_image_left``
================================================  ======================================================

The reply is our ``result`` message plus ``actions`` (the chosen ``horizon x 4`` trajectory, float32,
what openpi's action chunk is) and openpi's ``policy_timing`` (``{"infer_ms": ...}``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from aqf.serve.protocol import (
    InferRequest,
    ProtocolError,
    ServeLimits,
    check_id_and_token,
    decode_image,
    is_openpi_observation,
    names_shown,
    parse_request,
    request_int,
    request_text,
)

IMAGE_KEYS = ("observation/image", "image", "observation/exterior_image_1_left")
TASK_KEY = "prompt"
OPTIONAL_KEYS = ("instruction", "num_samples", "seed", "id", "token")
IGNORED_KEYS = (
    "observation/state",
    "state",
    "observation/joint_position",
    "observation/gripper_position",
    "observation/wrist_image",
    "observation/wrist_image_left",
)
ACCEPTED_KEYS = IMAGE_KEYS + (TASK_KEY,) + OPTIONAL_KEYS + IGNORED_KEYS


def _accepted() -> str:
    return (
        f"image keys: {', '.join(IMAGE_KEYS)}; text: {TASK_KEY} (required), instruction; optional: "
        f"{', '.join(OPTIONAL_KEYS[1:])}; ignored: {', '.join(IGNORED_KEYS)}"
    )


def to_uint8_hwc(value: Any) -> Any:
    """openpi's image conventions: channel-first frames are transposed, float frames in [0, 1] scaled
    to uint8. Anything else is passed on for :func:`aqf.serve.protocol.decode_image` to judge."""
    if not isinstance(value, np.ndarray):
        return value
    if value.ndim == 3 and value.shape[0] == 3 and value.shape[2] != 3:
        value = np.transpose(value, (1, 2, 0))
    if np.issubdtype(value.dtype, np.floating):
        if not np.isfinite(value).all() or value.min() < 0.0 or value.max() > 1.0:
            raise ProtocolError("a float image must hold values in [0, 1]")
        value = (255.0 * value).round().astype(np.uint8)
    return np.ascontiguousarray(value)


def parse_observation(msg: dict, limits: ServeLimits) -> InferRequest:
    """An openpi observation (a message without ``type``) as our :class:`InferRequest`."""
    keys = [str(k) for k in msg]
    unknown = sorted(k for k in keys if k not in ACCEPTED_KEYS)
    if unknown:
        raise ProtocolError(f"unknown observation key(s) {names_shown(unknown)}; accepted {_accepted()}")
    images = [k for k in IMAGE_KEYS if k in msg]
    if not images:
        raise ProtocolError(f"the observation has no image; accepted {_accepted()}")
    if len(images) > 1:
        raise ProtocolError(
            f"the observation has {len(images)} images ({', '.join(images)}); send exactly one of "
            f"{', '.join(IMAGE_KEYS)}"
        )
    image = decode_image(to_uint8_hwc(msg[images[0]]), limits)
    return InferRequest(
        image=image,
        task=request_text(msg, TASK_KEY, limits, True),
        instruction=request_text(msg, "instruction", limits, False),
        num_samples=request_int(msg, "num_samples", 1, limits.max_samples),
        seed=request_int(msg, "seed", 0, 2**63 - 1) or 0,
        id=msg.get("id"),
    )


def openpi_reply(result: dict) -> dict:
    """Our result with openpi's reply fields added (``actions``, ``policy_timing``)."""
    if result.get("type") != "result":
        return result
    infer_s = result.get("timings", {}).get("total_inference")
    out = {**result, "actions": np.asarray(result["trajectory"], dtype=np.float32)}
    if infer_s is not None:
        out["policy_timing"] = {"infer_ms": round(1000.0 * float(infer_s), 3)}
    return out


__all__ = [
    "IMAGE_KEYS",
    "TASK_KEY",
    "OPTIONAL_KEYS",
    "IGNORED_KEYS",
    "ACCEPTED_KEYS",
    "parse_observation",
    "openpi_reply",
    "to_uint8_hwc",
]


def parse_message(msg: Any, limits: ServeLimits, openpi: bool) -> tuple[str, InferRequest | None]:
    """A decoded message of either protocol: with ``openpi``, a map without ``type`` is read as an
    openpi observation; everything else is our protocol (:func:`aqf.serve.protocol.parse_request`)."""
    if openpi and isinstance(msg, dict) and is_openpi_observation(msg):
        check_id_and_token(msg)
        return "infer", parse_observation(msg, limits)
    return parse_request(msg, limits, openpi)
