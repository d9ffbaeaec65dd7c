"""Sequence construction (paper §3, Supplement A.4): the chat template around
``[B_I, I_t, E_I, P(g_t), B_S, s_t, E_S]``.

    <|im_start|>system\\n{system}<|im_end|>\\n
    <|im_start|>user\\n<|vision_start|><|image_pad|> x N<|vision_end|>{task}<|im_end|>\\n
    <|im_start|>assistant\\n{bridge}<|instr_start|>{instruction}<|instr_end|>

The system turn is left out where ``backbone.system_prompt`` is empty (the tiny and study presets).

B_I / E_I are the vision markers; the processor expands ``<|image_pad|>`` to the image's N visual
tokens. Labels are -100 everywhere except the supervised span: B_S, the instruction and E_S (the
special-token branch supervises its boundary tokens). Other pretraining answers are supervised up to
and including the ``<|im_end|>`` that closes them. The optional ``bridge`` text is part of the prompt.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from aqf.errors import AQFError
from aqf.model.configuration_backbone import BackboneConfig
from aqf.model.processor import FramePatcher, check_image
from aqf.model.tokenizer import IM_END, INSTR_END, INSTR_START, token_ids
from aqf.text_rules import check_plain_text

IGNORE = -100


@dataclass
class Encoded:
    """One sample. ``input_ids``, ``labels``, ``mm_token_type_ids``: (T,); ``pixel_values``:
    (patches, C * temporal * patch^2); ``image_grid_thw``: (1, 3)."""

    input_ids: torch.Tensor
    labels: torch.Tensor
    mm_token_type_ids: torch.Tensor
    pixel_values: torch.Tensor
    image_grid_thw: torch.Tensor


class SequenceBuilder:
    TOKEN_CACHE_SIZE = 4096  # distinct (text, visual tokens) pairs whose token ids are kept

    def __init__(self, processor, cfg: BackboneConfig | None = None) -> None:
        self.processor = processor
        self.cfg = cfg or BackboneConfig()
        self.ids = token_ids(processor.tokenizer)
        self._patcher = FramePatcher(processor.image_processor)
        self._token_ids: dict[tuple[str, int], tuple[torch.Tensor, torch.Tensor]] = {}
        # per task text: its chat-templated prompt; per (prompt, visual tokens): the prompt's ids
        # (a training row re-rendered the template and re-tokenized the prompt, ~0.7 ms a row)
        self._prompt_texts: dict[str, str] = {}
        self._prompt_ids: dict[tuple[str, int], list[int]] = {}

    def _keep(self, cache: dict, key, value):
        """``value`` kept under ``key`` in ``cache``, the oldest entry dropped past
        ``TOKEN_CACHE_SIZE`` (dicts keep insertion order); returns ``value``."""
        cache[key] = value
        if len(cache) > self.TOKEN_CACHE_SIZE:
            del cache[next(iter(cache))]
        return value

    def processor_frame(self, image) -> np.ndarray:
        """The (H, W, 3) uint8 frame at the image processor's size, whose :meth:`pixel_values` are
        those of encoding ``image``, bit for bit (a cache keeps it instead of the pixel values, a
        tenth of their bytes)."""
        return self._patcher.resize(check_image(image))

    def pixel_values(self, frame: np.ndarray) -> torch.Tensor:
        """The pixel values (patches, C * temporal * patch^2) of a :meth:`processor_frame`."""
        return torch.from_numpy(self._patcher.patchify(frame)[0])

    def prompt_text(self, prompt: str) -> str:
        text = self._prompt_texts.get(prompt)
        return text if text is not None else self._keep(self._prompt_texts, prompt, self._render_prompt(prompt))

    def _render_prompt(self, prompt: str) -> str:
        check_plain_text(prompt, "the task text")
        msgs = []
        if self.cfg.system_prompt:
            msgs.append({"role": "system", "content": self.cfg.system_prompt})
        msgs.append({"role": "user", "content": [{"type": "image"}, {"type": "text", "text": prompt}]})
        text = self.processor.tokenizer.apply_chat_template(msgs, add_generation_prompt=True, tokenize=False)
        return text + self.cfg.bridge

    @staticmethod
    def instruction_target(instruction: str) -> str:
        check_plain_text(instruction, "the instruction")
        return f"{INSTR_START}{instruction}{INSTR_END}"

    def _run(self, text: str, image, frame: np.ndarray | None = None) -> dict:
        """The processor's output for one text with one image, bit for bit: the pixels from
        :class:`FramePatcher` (patchified from ``frame``, the image's :meth:`processor_frame`, where
        the caller has it: no second resize), and the token ids - which depend on the image only
        through its number of visual tokens - from the processor, kept per (text, tokens) after the
        first call. The processor's own call cost 3-6 ms per control step, a tenth of one robot's
        step."""
        from PIL import Image

        arr = check_image(image)
        pixel_values, grid = self._patcher(arr) if frame is None else self._patcher.patchify(frame)
        key = (text, int(grid.prod()))
        ids = self._token_ids.get(key)
        if ids is None:
            enc = self.processor(text=[text], images=[Image.fromarray(arr)], return_tensors="pt")
            ids = self._keep(self._token_ids, key, (enc["input_ids"], enc["mm_token_type_ids"]))
        return {
            "input_ids": ids[0].clone(),
            "mm_token_type_ids": ids[1].clone(),
            "pixel_values": torch.from_numpy(pixel_values),  # reshaped from a broadcast: its own copy
            "image_grid_thw": torch.from_numpy(grid),
        }

    def encode_prompt(self, image, prompt: str) -> Encoded:
        """The prompt alone (for generation): no labels."""
        enc = self._run(self.prompt_text(prompt), image)
        ids = enc["input_ids"][0]
        self._check_length(len(ids))
        return Encoded(
            ids, torch.full_like(ids, IGNORE), enc["mm_token_type_ids"][0], enc["pixel_values"], enc["image_grid_thw"]
        )

    def encode(
        self, image, prompt: str, answer: str, kind: str = "instruction", frame: np.ndarray | None = None
    ) -> Encoded:
        """Prompt + answer with labels on the answer span (see the module docstring). ``frame``:
        the image's :meth:`processor_frame`, where the caller has made it (the same result, one
        resize fewer)."""
        ptxt = self.prompt_text(prompt)
        target = self.instruction_target(answer) if kind == "instruction" else answer + IM_END
        full = self._run(ptxt + target, image, frame)
        ids = full["input_ids"][0]
        self._check_length(len(ids))
        n_img = int((ids == self.ids.image).sum())
        prompt_ids = self._prompt_ids.get((ptxt, n_img))
        if prompt_ids is None:
            expanded = ptxt.replace("<|image_pad|>", "<|image_pad|>" * n_img)
            ids_of = self.processor.tokenizer(expanded, add_special_tokens=False)["input_ids"]
            prompt_ids = self._keep(self._prompt_ids, (ptxt, n_img), ids_of)
        n_prompt = len(prompt_ids)
        if ids[:n_prompt].tolist() != prompt_ids:
            raise AQFError(f"the prompt does not tokenize as a prefix of the sequence for {answer!r}")
        labels = torch.full_like(ids, IGNORE)
        labels[n_prompt:] = ids[n_prompt:]
        if kind == "instruction":
            starts = (ids == self.ids.instr_start).nonzero().flatten()
            if len(starts) != 1 or int(starts[0]) != n_prompt or int(ids[-1]) != self.ids.instr_end:
                raise AQFError(f"instruction span not where expected in the sequence for {answer!r}")
        return Encoded(ids, labels, full["mm_token_type_ids"][0], full["pixel_values"], full["image_grid_thw"])

    def _check_length(self, n: int) -> None:
        if n > self.cfg.max_length:
            raise AQFError(
                f"sequence of {n} tokens exceeds backbone.max_length = {self.cfg.max_length}; lower "
                "backbone.max_pixels (fewer visual tokens) or raise backbone.max_length"
            )

    def collate(self, samples: list[Encoded], padding_side: str = "right") -> dict[str, torch.Tensor]:
        """Pads a list of samples into a batch (``padding_side`` right for training, left for generation)."""
        if padding_side not in ("left", "right"):
            raise AQFError(f"padding_side must be left or right, got {padding_side!r}")
        T = max(len(s.input_ids) for s in samples)
        B = len(samples)
        input_ids = torch.full((B, T), self.ids.pad, dtype=torch.long)
        labels = torch.full((B, T), IGNORE, dtype=torch.long)
        attn = torch.zeros((B, T), dtype=torch.long)
        mm = torch.zeros((B, T), dtype=samples[0].mm_token_type_ids.dtype)
        for i, s in enumerate(samples):
            n = len(s.input_ids)
            sl = slice(T - n, T) if padding_side == "left" else slice(0, n)
            input_ids[i, sl] = s.input_ids
            labels[i, sl] = s.labels
            attn[i, sl] = 1
            mm[i, sl] = s.mm_token_type_ids
        return {
            "input_ids": input_ids,
            "attention_mask": attn,
            "labels": labels,
            "mm_token_type_ids": mm,
            "pixel_values": torch.cat([s.pixel_values for s in samples], 0),
            "image_grid_thw": torch.cat([s.image_grid_thw for s in samples], 0),
        }


def frame_array(image) -> np.ndarray:
    """A dataset image (PIL) or array as the (H, W, 3) uint8 array the builder takes."""
    from PIL import Image

    if isinstance(image, Image.Image):
        image = image.convert("RGB")
    return check_image(image)
