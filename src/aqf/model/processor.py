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


class FramePatcher:
    """The image processor's ``pixel_values`` and ``image_grid_thw`` for one RGB uint8 frame, bit for
    bit, without the processor's per-call work.

    ``Qwen2VLImageProcessorPil`` validates and converts its input, resizes with PIL, rescales in
    float64, normalises in float32 and patchifies: 3-6 ms for a 224x224 frame on this project's CPU,
    a tenth of one robot's control step. Here the resize is the same PIL call (same filter, skipped
    when the size already fits, as PIL itself does); a uint8 channel takes only 256 values, so the
    rescale and normalisation are a per-channel lookup table computed with the processor's own
    float operations; the patch layout is the processor's reshape."""

    def __init__(self, image_processor) -> None:
        ip = image_processor
        self.patch, self.merge, self.temporal = int(ip.patch_size), int(ip.merge_size), int(ip.temporal_patch_size)
        self.image_processor = ip  # its pixel budget is read at each call (loading may set it later)
        values = np.arange(256, dtype=np.uint8)[None, :].repeat(3, 0)  # (C, 256), what rescale sees
        lut = values.astype(np.float64) * ip.rescale_factor if ip.do_rescale else values
        lut = lut.astype(np.float32)
        if ip.do_normalize:  # as transformers' normalize: float32 (x - mean) / std per channel
            mean = np.array(ip.image_mean, dtype=np.float32)[:, None]
            std = np.array(ip.image_std, dtype=np.float32)[:, None]
            lut = (lut - mean) / std
        self.lut = np.ascontiguousarray(lut, dtype=np.float32)  # (C, 256)

    def target_size(self, height: int, width: int) -> tuple[int, int]:
        from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import smart_resize

        ip = self.image_processor
        if not ip.do_resize:
            return height, width
        lo, hi = ip.size["shortest_edge"], ip.size["longest_edge"]
        return smart_resize(height, width, factor=self.patch * self.merge, min_pixels=lo, max_pixels=hi)

    def __call__(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``frame``: (H, W, 3) uint8 (see :func:`check_image`). Returns pixel values
        (grid_h * grid_w, 3 * temporal * patch^2), float32, and the grid (1, 3) int64."""
        return self.patchify(self.resize(frame))

    def resize(self, frame: np.ndarray) -> np.ndarray:
        """``frame`` (H, W, 3) uint8 at the processor's size (the frame itself where it fits):
        :meth:`patchify` of it gives the original's pixel values, from a tenth of their bytes (what
        a cache of encoded rows keeps). Not idempotent in general (with ``min_pixels ==
        max_pixels`` a resized frame can resize again), so it is patchified, never resized again."""
        from PIL import Image

        H, W = self.target_size(*frame.shape[:2])
        if (H, W) != frame.shape[:2]:  # transformers' resize: PIL, the processor's filter, no reducing gap
            resample = self.image_processor.resample
            frame = np.asarray(Image.fromarray(frame).resize((W, H), resample=resample, reducing_gap=None))
        return frame

    def patchify(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel values and grid (as :meth:`__call__`) of a frame that :meth:`resize` returned."""
        H, W = frame.shape[:2]
        unit = self.patch * self.merge
        if H % unit or W % unit:
            raise AQFError(f"a {H} x {W} frame does not tile into {unit} x {unit} patches: pass a resized frame")
        p, m, t = self.patch, self.merge, self.temporal
        image = np.stack([self.lut[c][frame[:, :, c]] for c in range(3)])  # (C, H, W) float32
        gh, gw = H // p, W // p
        patches = image.reshape(3, gh // m, m, p, gw // m, m, p).transpose(
            1, 4, 2, 5, 0, 3, 6
        )  # (gh, gw, mh, mw, C, ph, pw)
        patches = np.broadcast_to(patches[:, :, :, :, :, None], (*patches.shape[:5], t, p, p))
        return patches.reshape(gh * gw, 3 * t * p * p), np.array([[1, gh, gw]], dtype=np.int64)
