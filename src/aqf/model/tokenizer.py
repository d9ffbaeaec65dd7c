"""The project's tokenizer: byte-level BPE trained with ``tokenizers`` on the project's own text,
carrying Qwen2.5-VL's special tokens and the instruction boundary tokens B_S / E_S.

The special tokens come first, so their ids are fixed: ``<|endoftext|>`` 0 (padding), ``<|im_start|>``
1, ``<|im_end|>`` 2 (end of a turn, eos), ``<|vision_start|>`` 3 (B_I), ``<|vision_end|>`` 4 (E_I),
``<|image_pad|>`` 5, ``<|video_pad|>`` 6, ``<|instr_start|>`` 7 (B_S), ``<|instr_end|>`` 8 (E_S).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aqf.errors import AQFError

ENDOFTEXT = "<|endoftext|>"
IM_START, IM_END = "<|im_start|>", "<|im_end|>"
VISION_START, VISION_END = "<|vision_start|>", "<|vision_end|>"
IMAGE_PAD, VIDEO_PAD = "<|image_pad|>", "<|video_pad|>"
INSTR_START, INSTR_END = "<|instr_start|>", "<|instr_end|>"
SPECIAL_TOKENS = (ENDOFTEXT, IM_START, IM_END, VISION_START, VISION_END, IMAGE_PAD, VIDEO_PAD, INSTR_START, INSTR_END)
BOUNDARY_TOKENS = (INSTR_START, INSTR_END)

# Qwen2.5-VL's chat template, restricted to what the project uses: text and image parts.
CHAT_TEMPLATE = (
    "{% for message in messages %}{{ '<|im_start|>' + message['role'] + '\n' }}"
    "{% if message['content'] is string %}{{ message['content'] }}{% else %}"
    "{% for part in message['content'] %}{% if part['type'] == 'image' %}"
    "{{ '<|vision_start|><|image_pad|><|vision_end|>' }}{% elif part['type'] == 'text' %}{{ part['text'] }}"
    "{% endif %}{% endfor %}{% endif %}{{ '<|im_end|>\n' }}{% endfor %}"
    "{% if add_generation_prompt %}{{ '<|im_start|>assistant\n' }}{% endif %}"
)


@dataclass(frozen=True)
class TokenIds:
    """Ids of the tokens sequence construction and parse_pack rely on."""

    pad: int
    im_start: int
    im_end: int
    vision_start: int
    vision_end: int
    image: int
    instr_start: int
    instr_end: int


def token_ids(tokenizer) -> TokenIds:
    """The special ids of ``tokenizer``; an error says what is missing and how to fix it."""
    check_tokenizer(tokenizer)
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
    pad = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else ids[ENDOFTEXT]
    return TokenIds(
        pad=int(pad),
        im_start=ids[IM_START],
        im_end=ids[IM_END],
        vision_start=ids[VISION_START],
        vision_end=ids[VISION_END],
        image=ids[IMAGE_PAD],
        instr_start=ids[INSTR_START],
        instr_end=ids[INSTR_END],
    )


def check_tokenizer(tokenizer) -> None:
    """Every special token must exist and encode to exactly one id."""
    for t in SPECIAL_TOKENS:
        ids = tokenizer.encode(t, add_special_tokens=False)
        if len(ids) != 1 or tokenizer.convert_tokens_to_ids(t) in (None, tokenizer.unk_token_id):
            what = "the instruction boundary token" if t in BOUNDARY_TOKENS else "the special token"
            raise AQFError(
                f"tokenizer lacks {what} {t} as a single id (it encodes to {len(ids)} ids); "
                "load it through aqf (aqf.model.backbone.load_backbone adds the tokens) or rebuild "
                "it with `aqf backbone build-tiny`"
            )


def add_special_tokens(tokenizer) -> int:
    """Adds whichever special tokens a (real Qwen2.5-VL) tokenizer lacks; returns how many were added."""
    missing = [
        t
        for t in SPECIAL_TOKENS
        if tokenizer.convert_tokens_to_ids(t) in (None, tokenizer.unk_token_id)
        or len(tokenizer.encode(t, add_special_tokens=False)) != 1
    ]
    added = tokenizer.add_special_tokens({"additional_special_tokens": missing}) if missing else 0
    if tokenizer.pad_token is None:
        tokenizer.pad_token = ENDOFTEXT
    return int(added)


def training_corpus(seed: int = 0, n_random: int = 4000) -> list[str]:
    """Text the tokenizer is trained on: task texts, every instruction template with its lexical
    variants, pretraining questions and answers, and the chat scaffolding."""
    from aqf.data.grammar import COLORS, DOORWAY_NOUNS, OBJECT_NOUNS, PATHWAY_NOUNS, QUALIFIERS, SURFACES
    from aqf.data.tasks import TASK_FORMS
    from aqf.data.vl_tasks import answer_vocabulary, question_forms
    from aqf.model.configuration_backbone import DEFAULT_SYSTEM_PROMPT

    out: list[str] = ["system", "user", "assistant", DEFAULT_SYSTEM_PROMPT]
    nouns = [n for ns in OBJECT_NOUNS.values() for n in ns]
    for form in TASK_FORMS:
        out += [form.format(noun=n) for n in nouns]
    quals = [q for qs in QUALIFIERS.values() for q in qs]
    for forms in SURFACES.values():
        for f in forms:
            for side in ("left", "right"):
                t = f.replace("{side}", side)
                for slot in ["the " + n for n in nouns + list(PATHWAY_NOUNS) + list(DOORWAY_NOUNS)]:
                    out.append(t.replace("{slot}", slot))
    rng = np.random.default_rng(seed)
    for _ in range(n_random):
        noun = nouns[int(rng.integers(len(nouns)))]
        phrase = f"the {COLORS[int(rng.integers(len(COLORS)))]} {noun} {quals[int(rng.integers(len(quals)))]}"
        out.append(phrase)
    out += question_forms() + answer_vocabulary()
    return out


def train_tokenizer(vocab_size: int = 1024, seed: int = 0):
    """A ``PreTrainedTokenizerFast`` (byte-level BPE) with the special tokens and the chat template."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=list(SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(training_corpus(seed), trainer)
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        eos_token=IM_END,
        pad_token=ENDOFTEXT,
        additional_special_tokens=list(SPECIAL_TOKENS[1:]),
        padding_side="right",
    )
    fast.chat_template = CHAT_TEMPLATE
    check_tokenizer(fast)
    return fast
