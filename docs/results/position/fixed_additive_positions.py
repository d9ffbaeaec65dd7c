"""A quick test made before ``image_position`` existed: copy an ``aqf probe interface`` feature cache
and add to every visual token (the vision-encoder tokens and the layer-0 image latent) a fixed
random projection of the same 2-D sine-cosine features (4 frequencies, row-major 5 x 5 grid),
scaled to the tokens' standard deviation; the probe then trains on the copy unchanged.

Usage: python fixed_additive_positions.py SRC_PROBE_OUT DST_PROBE_OUT
(then: aqf probe interface ... --out DST_PROBE_OUT, which reuses DST_PROBE_OUT/cache).
Made with the cache format 1 (no image_grid); a square grid is assumed.
"""

import math
import os
import sys

import torch
from safetensors import safe_open
from safetensors.torch import save_file


def main(src: str, dst: str) -> None:
    os.makedirs(f"{dst}/cache", exist_ok=True)
    for split in ("train", "val"):
        with safe_open(f"{src}/cache/{split}.safetensors", framework="pt") as f:
            meta = f.metadata()
            t = {k: f.get_tensor(k) for k in f.keys()}
        n, d = t["image_tokens"].shape[1:]
        g = int(round(n**0.5))
        k = torch.arange(n)
        r, c = (k // g + 0.5) / g, (k % g + 0.5) / g
        feats = []
        for fr in (1, 2, 4, 8):
            for v in (r, c):
                feats += [torch.sin(math.pi * fr * v), torch.cos(math.pi * fr * v)]
        pe = torch.stack(feats, -1)  # (n, 16)
        w = torch.randn(16, d, generator=torch.Generator().manual_seed(0))
        add = pe @ w
        add = add / add.std() * t["image_tokens"].std()
        for key in ("image_tokens", "latent.0"):
            t[key] = (t[key] + add).contiguous()
        save_file(t, f"{dst}/cache/{split}.safetensors", metadata=meta)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    main(*sys.argv[1:])
