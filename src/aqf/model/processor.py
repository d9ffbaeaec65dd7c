"""The Qwen2.5-VL processor without torchvision.

``Qwen2_5_VLProcessor`` wants a video processor, and building one needs torchvision; the subclass
below passes ``video_processor=None`` explicitly (see ../shared/notes/qwen2_5_vl-offline.md). Load it
with :meth:`NavProcessor.from_pretrained` — ``AutoProcessor`` would return only the tokenizer.
"""

from __future__ import annotations

import numpy as np
from transformers import Qwen2_5_VLProcessor, Qwen2VLImageProcessorPil

from aqf.errors import AQFError


class NavProcessor(Qwen2_5_VLProcessor):
    """Image processor + tokenizer of the project (images only, no video)."""

    def __init__(self, image_processor=None, tokenizer=None, chat_template=None, **kwargs):
        kwargs.pop("video_processor", None)
        super().__init__(
            image_processor=image_processor,
            tokenizer=tokenizer,
            video_processor=None,
            chat_template=chat_template,
            **kwargs,
        )

    @classmethod
    def from_pretrained(cls, path, **kwargs):
        from transformers import AutoTokenizer

        try:
            tok = AutoTokenizer.from_pretrained(str(path), **kwargs)
            ip = Qwen2VLImageProcessorPil.from_pretrained(str(path))
        except (OSError, ValueError) as exc:
            raise AQFError(f"'{path}' holds no Qwen2.5-VL tokenizer and image processor ({exc})") from None
        return cls(image_processor=ip, tokenizer=tok, chat_template=getattr(tok, "chat_template", None))


def build_processor(
    tokenizer, min_pixels: int, max_pixels: int, patch_size: int = 14, merge_size: int = 2, temporal_patch_size: int = 2
) -> NavProcessor:
    """A processor whose images are resized (sides multiples of patch * merge) into the pixel budget."""
    ip = Qwen2VLImageProcessorPil(
        size={"shortest_edge": int(min_pixels), "longest_edge": int(max_pixels)},
        patch_size=patch_size,
        merge_size=merge_size,
        temporal_patch_size=temporal_patch_size,
    )
    return NavProcessor(image_processor=ip, tokenizer=tokenizer, chat_template=tokenizer.chat_template)


def check_image(image) -> np.ndarray:
    """An RGB uint8 (H, W, 3) array from a PIL image or array; other modes and shapes are errors."""
    from PIL import Image

    if isinstance(image, Image.Image):
        if image.mode != "RGB":
            raise AQFError(f"images must be RGB, got mode {image.mode} (convert with image.convert('RGB'))")
        image = np.asarray(image)
    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise AQFError(f"images must have shape (H, W, 3), got {arr.shape}")
    if arr.dtype != np.uint8:
        raise AQFError(f"images must be uint8, got {arr.dtype}")
    if min(arr.shape[:2]) < 28:
        raise AQFError(f"images must be at least 28 pixels on each side, got {arr.shape[:2]}")
    return arr


def visual_tokens(processor, height: int, width: int) -> int:
    """Visual tokens the processor produces for an image of this size (after resizing and merging)."""
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import smart_resize

    ip = processor.image_processor
    factor = ip.patch_size * ip.merge_size
    h, w = smart_resize(
        height, width, factor=factor, min_pixels=ip.size["shortest_edge"], max_pixels=ip.size["longest_edge"]
    )
    return (h // factor) * (w // factor)
