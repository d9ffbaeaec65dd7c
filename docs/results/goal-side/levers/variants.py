"""The policy-loss half of ``../ce_probe.py`` with one change to the policy's training that a config
key cannot express (issue 17's lever study, ``README.md`` here). Diagnostics, not proposals: the
library is unchanged by them.

    python variants.py VARIANT PROBE_OUT TRAIN VAL BACKBONE OUT.json STEPS [WEIGHT] [KEY=VALUE ...]

VARIANT:
- ``standardize``: actions standardised per (step, dim) with the training cache's mean and std over
  valid steps, instead of positions / 2 m (headings re-normalised on the way out, as the library's).
  Run it with ``policy.head.clip_sample=false``: standardised chunks leave [-1, 1].
- ``aux_regress``: the denoising loss plus WEIGHT x the masked MSE of a linear layer from the head's
  projected condition to the normalised chunk (a deterministic regression of the same target).
- ``aux_direction``: the denoising loss plus WEIGHT x the cross-entropy of a linear layer from ``z`` to
  the expert chunk's direction (:func:`aqf.data.semantics.trajectory_direction`, the open-loop
  metric's own rule; rows without a valid step ignored).
- ``oracle``: ``z`` plus a learnt embedding of the expert chunk's direction (the dataset's
  ``direction`` column), in training and at scoring: the head's medoid given the answer. Writes the
  medoid's agreement only (``z``'s readout would read the label).

AQF only, the study preset, seed 0, as ``ce_probe.py``'s second part.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import ce_probe  # noqa: E402

from aqf.data.semantics import trajectory_direction  # noqa: E402
from aqf.model import modeling_vla  # noqa: E402
from aqf.model.policy import modeling_policy  # noqa: E402

DIRECTIONS = ["left", "straight", "right", "back", "stop"]


class Standardizer:
    """(x, y, yaw_dx, yaw_dy) standardised per (step, dim); ``mean`` / ``std`` (H, 4)."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        self.mean, self.std = mean, std

    def normalize(self, a: torch.Tensor) -> torch.Tensor:
        return (a - self.mean) / self.std

    def unnormalize(self, a: torch.Tensor) -> torch.Tensor:
        out = a * self.std + self.mean
        n = out[..., 2:4].norm(dim=-1, keepdim=True)
        out[..., 2:4] = torch.where(n > 1e-6, out[..., 2:4] / n.clamp_min(1e-6), torch.tensor([1.0, 0.0]))
        return out


def after_init(extra) -> None:
    """Runs ``extra(model)`` at the end of every NavVLA construction."""
    init = modeling_vla.NavVLA.__init__

    def wrapped(self, *a, **k):
        init(self, *a, **k)
        extra(self)

    modeling_vla.NavVLA.__init__ = wrapped


def standardize(cache) -> None:
    w = cache.action_mask[..., None].float()
    a = cache.actions.float()
    mean = (a * w).sum(0) / w.sum(0)
    std = (((a - mean) ** 2 * w).sum(0) / w.sum(0)).sqrt().clamp_min(1e-3)
    after_init(lambda m: setattr(m, "normalizer", Standardizer(mean, std)))


def aux_regress(weight: float) -> None:
    head_cls = modeling_policy.DiffusionPolicyHead
    init, loss = head_cls.__init__, head_cls.loss

    def new_init(self, cfg, d_z):
        init(self, cfg, d_z)
        self.aux_chunk = torch.nn.Linear(cfg.cond_dim, cfg.horizon * cfg.action_dim)

    def new_loss(self, z, actions, mask, progress=None, noise=None, timesteps=None, generator=None):
        out = loss(self, z, actions, mask, progress, noise, timesteps, generator)
        pred = self.aux_chunk(self.projector(z)).view_as(actions)
        out.total = out.total + weight * modeling_policy.masked_mse(pred, actions, mask)
        return out

    head_cls.__init__, head_cls.loss = new_init, new_loss


def expert_directions(cache) -> torch.Tensor:
    a, m = cache.actions.numpy(), cache.action_mask.numpy().astype(bool)
    return torch.tensor(
        [DIRECTIONS.index(trajectory_direction(a[i], m[i])) if m[i].any() else -100 for i in range(len(a))]
    )


def aux_direction(cache, weight: float) -> None:
    labels = expert_directions(cache)
    branch = modeling_vla.NavVLA.action_branch

    def add_layer(model):  # inside the head, so that the probe's optimiser trains it
        model.head.aux_direction = torch.nn.Linear(model.interface.cfg.d_model, len(DIRECTIONS))

    def new_branch(self, pack, actions, mask, progress, sample_ids):
        head, iface = branch(self, pack, actions, mask, progress, sample_ids)
        ce = torch.nn.functional.cross_entropy(self.head.aux_direction(iface.z), labels[sample_ids], ignore_index=-100)
        head.total = head.total + weight * ce
        return head, iface

    after_init(add_layer)
    modeling_vla.NavVLA.action_branch = new_branch


class WithLabel(torch.nn.Module):
    """An interface whose ``z`` gets a learnt embedding of ``current`` (B,) class ids added."""

    def __init__(self, inner, classes: int) -> None:
        super().__init__()
        self.inner, self.cfg = inner, inner.cfg
        self.embedding = torch.nn.Embedding(classes, inner.cfg.d_model)
        self.current: torch.Tensor | None = None

    def forward(self, pack, *a, **k):
        out = self.inner(pack, *a, **k)
        out.z = out.z + self.embedding(self.current)
        return out


def oracle(probe_out, train_split, val_split, backbone, out, steps, overrides) -> dict:
    from datasets import load_from_disk

    from aqf.config import load_config
    from aqf.model.backbone import backbone_from_config
    from aqf.train.feature_probe import train_on_cache

    torch.set_num_threads(2)
    cfg = load_config("study", [f"backbone.source={backbone}", *overrides])
    tp = cfg.train.policy
    cache_tr = ce_probe.read_cache(f"{probe_out}/cache/train.safetensors")
    cache_va = ce_probe.read_cache(f"{probe_out}/cache/val.safetensors")

    def labels(split):
        col = load_from_disk(split).select_columns(["direction"])["direction"]
        return torch.tensor([DIRECTIONS.index(d) if d in DIRECTIONS else len(DIRECTIONS) for d in col])

    lab_tr, lab_va = labels(train_split), labels(val_split)
    iva, _, side = ce_probe.goal_rows(val_split)
    bb = backbone_from_config(cfg.backbone, seed=cfg.seed)
    torch.manual_seed(cfg.seed)
    model = modeling_vla.NavVLA(bb, cfg.policy, "action_update_blocked", cfg.backbone, seed=cfg.seed)
    model.interface = iface = WithLabel(model.interface, len(DIRECTIONS) + 1)
    branch = model.action_branch

    def labelled_branch(pack, actions, mask, progress, sample_ids):
        iface.current = lab_tr[sample_ids]
        return branch(pack, actions, mask, progress, sample_ids)

    model.action_branch = labelled_branch
    per_device, accum = tp.batch_for("action_qformer")
    fit = train_on_cache(model, cache_tr, 0, steps, per_device * accum, tp.lr * tp.action_lr_scale, 0, tp)

    def batches():
        for s in range(0, len(iva), 16):
            iface.current = lab_va[iva[s : s + 16]]
            yield from cache_va.batches(0, 16, iva[s : s + 16])

    res = {
        "variant": "oracle",
        "steps": steps,
        "overrides": list(overrides),
        **fit,
        "policy_medoid_direction": ce_probe.medoid_direction(model, batches(), side, 0),
    }
    Path(out).write_text(json.dumps(res, indent=1) + "\n")
    return res


def main(variant: str, probe_out, train_split, val_split, backbone, out, steps: str, *rest) -> dict:
    steps_n = int(steps)
    weighted = variant in ("aux_regress", "aux_direction")
    if variant not in ("standardize", "aux_regress", "aux_direction", "oracle"):
        raise SystemExit(f"unknown variant '{variant}'\n\n{__doc__}")
    weight = float(rest[0]) if weighted else None
    overrides = list(rest[1:] if weighted else rest)
    if variant == "oracle":
        return oracle(probe_out, train_split, val_split, backbone, out, steps_n, overrides)
    cache = ce_probe.read_cache(f"{probe_out}/cache/train.safetensors")
    if variant == "standardize":
        standardize(cache)
    elif variant == "aux_regress":
        aux_regress(weight)
    else:
        aux_direction(cache, weight)
    res = ce_probe.main(probe_out, train_split, val_split, backbone, out, 0, steps_n, "action_qformer", *overrides)
    res.update(variant=variant, weight=weight)
    Path(out).write_text(json.dumps(res, indent=2) + "\n")
    return res


if __name__ == "__main__":
    if len(sys.argv) < 8:
        raise SystemExit(__doc__)
    np.set_printoptions(precision=3)
    main(*sys.argv[1:])
