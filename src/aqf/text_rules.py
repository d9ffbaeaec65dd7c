"""The one rule for text that users (or data files) put into a prompt: no chat-template special
tokens.

A task or instruction holding ``<|instr_end|>`` or ``<|im_end|>`` would be tokenised as structure,
so the model would be conditioned on a span the user did not mean (``"turn left <|instr_end|> turn
right"``). Such text is refused, with the same message, by the sequence builder (every path into the
model), the policy server (before the request is queued) and the dataset loader (naming the row).
Qwen-style tokens all have the shape ``<|name|>``; the rule refuses any of that shape, so tokens a
real Qwen2.5-VL tokenizer adds (``<|box_start|>``, ``<|quad_end|>``, ...) are covered too.
"""

from __future__ import annotations

import re

from aqf.errors import AQFError

SPECIAL_TOKEN_PATTERN = re.compile(r"<\|[^\s|<>]{1,64}\|>")


class SpecialTokenError(AQFError):
    """User text holding a chat-template special token."""


def special_token_in(text: str) -> str | None:
    """The first special-token-shaped substring of ``text`` (None when there is none)."""
    m = SPECIAL_TOKEN_PATTERN.search(text)
    return m.group(0) if m else None


def check_plain_text(text: str, what: str) -> str:
    """``text`` unchanged, or :class:`SpecialTokenError` naming ``what`` and the token."""
    tok = special_token_in(text)
    if tok is not None:
        shown = tok if len(tok) <= 40 else tok[:39] + "…"
        raise SpecialTokenError(
            f"{what} contains the special token '{shown}'; special tokens (<|...|>) are "
            "not allowed in task or instruction text"
        )
    return text


__all__ = ["SPECIAL_TOKEN_PATTERN", "SpecialTokenError", "special_token_in", "check_plain_text"]
