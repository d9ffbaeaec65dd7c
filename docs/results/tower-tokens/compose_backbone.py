"""A backbone folder for the frozen-feature probe: the language model (and tokenizer, processor) of
one backbone with the vision tower of another (issue 17, docs/results/tower-tokens).

At ``backbone.hidden_layer: 0`` the features the interfaces read are the vision tower's merged
tokens and the instruction's word embeddings, so a tower pretrained at another pixel budget can be
probed beside the language model the study's policies use, without a new VL phase. The result is a
probe instrument, not a model to generate with (its language model never saw this tower).

Usage: python compose_backbone.py LM_BACKBONE TOWER_BACKBONE OUT
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from safetensors import safe_open
from safetensors.torch import save_file


def main(lm_dir: str, tower_dir: str, out: str) -> None:
    lm_dir, tower_dir, dst = Path(lm_dir), Path(tower_dir), Path(out)
    if dst.exists():
        sys.exit(f"error: {dst} exists; choose a new folder")
    with safe_open(lm_dir / "model.safetensors", "pt") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    with safe_open(tower_dir / "model.safetensors", "pt") as f:
        tower = {k: f.get_tensor(k) for k in f.keys() if k.startswith("visual.")}
    missing = sorted(k for k in tensors if k.startswith("visual.") and k not in tower)
    if missing or any(tensors[k].shape != v.shape for k, v in tower.items() if k in tensors):
        sys.exit(f"error: the two towers differ in shape or keys (first missing: {missing[:3]})")
    tmp = dst.with_name(dst.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(lm_dir, tmp)
    save_file({**tensors, **tower}, str(tmp / "model.safetensors"), metadata={"format": "pt"})
    tmp.rename(dst)
    print(f"{dst}: {len(tower)} tower tensors from {tower_dir}, the rest from {lm_dir}")


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    main(*sys.argv[1:])
