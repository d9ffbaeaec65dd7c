"""The frozen-feature probe (``aqf probe interface``): how well an action-facing interface and the
diffusion head can use a *frozen* backbone's parse_pack features, found in minutes instead of a
policy run's half hour.

1. **Cache** (:func:`cache_features`): one teacher-forced backbone forward per row (the labeled
   instruction in the sequence, as in training), keeping what parse_pack hands the interfaces: the
   vision encoder's image tokens and, for every requested ``backbone.hidden_layer``, the language
   model's hidden states at the image positions and over the instruction span, plus the action
   chunk. Written once per split to ``OUT/cache/SPLIT.safetensors`` and reused while the backbone,
   the data and the layers are the same (the file's header records them).
2. **Train** (:func:`train_on_cache`): interface + head from scratch on the cached packs with the
   policy's own loss (:meth:`NavVLA.action_branch`: the masked denoising loss over ``noise_draws``
   draws per sample), AdamW at the action side's rate (``train.policy.lr x action_lr_scale``), cosine
   schedule with warmup, gradient clipping, the configured effective batch. The backbone never runs.
3. **Score** (:func:`aqf.eval.open_loop.open_loop_scores`, the open-loop report of ``aqf train
   policy``): medoid direction agreement and ADE on the held-out split with the majority-direction
   and mean-chunk baselines, and the left-right separation at the four levels.

The probe is what a policy run under ``action_update_blocked`` trains (the action loss reaches only
the interface and the head) without the language loss, which cannot change a frozen backbone.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from aqf.errors import AQFError
from aqf.io import atomic_write_json, ensure_writable_dir
from aqf.model.parse_pack import DetachFlags, ParsePack, build_parse_pack, pad_parts

CACHE_FORMAT = 2  # 2: image_grid


@dataclass
class FeatureCache:
    """One split's cached features. ``image_tokens`` (R, N_I, D_v) and ``image_mask`` (R, N_I);
    per layer ``latent[layer]`` (R, N_I, D) and ``instruction[layer]`` (R, N_S, D) with
    ``instruction_mask`` (R, N_S); ``has_start`` / ``has_end`` (R,); ``actions`` (R, H, 4),
    ``action_mask`` (R, H), ``progress`` (R, H); ``classes`` the rows' left-right separation classes;
    ``image_grid`` (R, 2) each frame's merged token grid (rows, columns)."""

    image_tokens: torch.Tensor
    image_mask: torch.Tensor
    latent: dict[int, torch.Tensor]
    instruction: dict[int, torch.Tensor]
    instruction_mask: torch.Tensor
    has_start: torch.Tensor
    has_end: torch.Tensor
    actions: torch.Tensor
    action_mask: torch.Tensor
    progress: torch.Tensor
    classes: list[str | None]
    image_grid: torch.Tensor

    def __len__(self) -> int:
        return len(self.actions)

    def pack(self, idx, layer: int) -> ParsePack:
        """The parse_pack of rows ``idx`` at ``layer``, trimmed to the longest real part."""
        idx = torch.as_tensor(idx, dtype=torch.long)
        im, sm = self.image_mask[idx], self.instruction_mask[idx]
        ni, ns = max(int(im.sum(1).max()), 1), max(int(sm.sum(1).max()), 1)
        return ParsePack(
            self.image_tokens[idx, :ni],
            self.latent[layer][idx, :ni],
            im[:, :ni],
            self.instruction[layer][idx, :ns],
            sm[:, :ns],
            self.has_start[idx],
            self.has_end[idx],
            detached=DetachFlags(True, True, True),
            image_grid=self.image_grid[idx],
        )

    def batches(self, layer: int, batch: int, rows: list[int] | None = None):
        """(pack, actions, action_mask, classes) over ``rows`` (default all) in order (for
        ``open_loop_scores``)."""
        rows = list(range(len(self))) if rows is None else list(rows)
        for s in range(0, len(rows), batch):
            idx = rows[s : s + batch]
            yield self.pack(idx, layer), self.actions[idx], self.action_mask[idx], [self.classes[i] for i in idx]


def _pad_stack(parts: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    return pad_parts(parts, parts[0].shape[-1], parts[0])


@torch.no_grad()
def cache_features(model, table, layers: list[int], batch: int = 16, show_progress: bool = True) -> FeatureCache:
    """Features of every row of ``table`` under ``model``'s (frozen) backbone at ``layers`` (the
    image latent at ``backbone.image_latent_layer`` when that is set, else at each layer)."""
    from tqdm import tqdm

    from aqf.eval.open_loop import separation_classes
    from aqf.model.modeling_vla import BACKBONE_INPUTS
    from aqf.model.policy_data import PolicyCollator, PolicyDataset
    from aqf.model.sequence import SequenceBuilder

    model.eval()
    builder = SequenceBuilder(model.processor, model.backbone_cfg)
    ds, coll = PolicyDataset(table, builder), PolicyCollator(builder)
    img, lat, ins = [], {la: [] for la in layers}, {la: [] for la in layers}
    starts, ends, acts, amask, prog, grids = [], [], [], [], [], []
    bar = tqdm(total=len(table), unit="row", desc="cache features", disable=not show_progress, dynamic_ncols=True)
    for s in range(0, len(table), batch):
        b = coll([ds[i] for i in range(s, min(s + batch, len(table)))])
        out = model.backbone(**{k: b[k] for k in BACKBONE_INPUTS}, output_hidden_states=True, logits_to_keep=1)
        grid = model.image_grid(b["image_grid_thw"])  # (B, 2), the same for every cached layer
        il = model.backbone_cfg.image_latent_layer
        for j, la in enumerate(layers):
            p = build_parse_pack(
                b["input_ids"],
                out.hidden_states[la],
                list(out.image_outputs.pooler_output),
                model.ids,
                attention_mask=b["attention_mask"],
                include_boundaries=model.backbone_cfg.include_boundaries,
                image_grid=grid,
                image_hidden=None if il is None else out.hidden_states[il],
            )
            for r in range(len(b["input_ids"])):
                if j == 0:
                    img.append(p.image_tokens[r, p.image_mask[r]].float())
                    starts.append(bool(p.has_start[r]))
                    ends.append(bool(p.has_end[r]))
                lat[la].append(p.image_latent[r, p.image_mask[r]].float())
                ins[la].append(p.instruction[r, p.instruction_mask[r]].float())
        acts.append(b["actions"])
        amask.append(b["action_mask"])
        prog.append(b["progress"])
        grids.append(grid)
        bar.update(len(b["input_ids"]))
    bar.close()
    image_tokens, image_mask = _pad_stack(img)
    latent = {la: _pad_stack(v)[0] for la, v in lat.items()}
    instruction = {la: _pad_stack(v)[0] for la, v in ins.items()}
    instruction_mask = _pad_stack(ins[layers[0]])[1]
    return FeatureCache(
        image_tokens,
        image_mask,
        latent,
        instruction,
        instruction_mask,
        torch.tensor(starts),
        torch.tensor(ends),
        torch.cat(acts),
        torch.cat(amask),
        torch.cat(prog),
        separation_classes(table, list(range(len(table)))),
        torch.cat(grids),
    )


def save_cache(cache: FeatureCache, path: Path, meta: dict) -> None:
    """``path`` (.safetensors) with the tensors and ``meta`` (plus the classes) in its header."""
    from safetensors.torch import save_file

    t = {
        "image_tokens": cache.image_tokens,
        "image_mask": cache.image_mask,
        "instruction_mask": cache.instruction_mask,
        "has_start": cache.has_start,
        "has_end": cache.has_end,
        "actions": cache.actions,
        "action_mask": cache.action_mask,
        "progress": cache.progress,
        "image_grid": cache.image_grid,
    }
    for la in cache.latent:
        t[f"latent.{la}"] = cache.latent[la]
        t[f"instruction.{la}"] = cache.instruction[la]
    header = {"meta": json.dumps(meta, sort_keys=True), "classes": json.dumps(cache.classes)}
    tmp = path.with_name(path.name + ".tmp")
    save_file({k: v.contiguous() for k, v in t.items()}, str(tmp), metadata=header)
    tmp.replace(path)  # atomic: a killed run leaves the old cache or none, never half a file


def load_cache(path: Path, meta: dict) -> FeatureCache | None:
    """The cache at ``path`` when it was made with ``meta``; None when absent or made otherwise."""
    from safetensors import safe_open

    if not path.is_file():
        return None
    try:
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
            if json.loads(header.get("meta", "null")) != json.loads(json.dumps(meta, sort_keys=True)):
                return None
            t = {k: f.get_tensor(k) for k in f.keys()}
            classes = json.loads(header["classes"])
    except Exception as exc:  # a truncated or foreign file: say so rather than train on it
        raise AQFError(f"the feature cache '{path}' cannot be read ({exc}); delete it to rebuild it") from None
    layers = sorted(int(k.split(".", 1)[1]) for k in t if k.startswith("latent."))
    return FeatureCache(
        t["image_tokens"],
        t["image_mask"],
        {la: t[f"latent.{la}"] for la in layers},
        {la: t[f"instruction.{la}"] for la in layers},
        t["instruction_mask"],
        t["has_start"],
        t["has_end"],
        t["actions"],
        t["action_mask"],
        t["progress"],
        classes,
        t["image_grid"],
    )


def backbone_fingerprint(folder: str | Path) -> str:
    """sha256 of the backbone folder's weight files (what the cached features depend on)."""
    h = hashlib.sha256()
    files = sorted(Path(folder).glob("*.safetensors"))
    if not files:
        raise AQFError(f"'{folder}' holds no .safetensors weights (expected a backbone folder)")
    for f in files:
        h.update(f.name.encode())
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


def train_on_cache(
    model,
    cache: FeatureCache,
    layer: int,
    steps: int,
    batch: int,
    lr: float,
    seed: int,
    tp,
    show_progress: bool = True,
    rows: list[int] | None = None,
) -> dict:
    """Trains ``model``'s interface and head on ``cache`` at ``layer`` for ``steps`` optimizer steps
    of ``batch`` rows drawn from ``rows`` (default: all of the cache's; ``tp``: ``train.policy``, for
    the rate schedule, warmup, weight decay and clipping); returns the loss curve and the wall time."""
    from tqdm import tqdm
    from transformers import get_scheduler

    pool = np.arange(len(cache)) if rows is None else np.asarray(rows, dtype=np.int64)
    if len(pool) == 0:
        raise AQFError("the probe was given no rows to train on")
    params = [p for m in (model.interface, model.head) for p in m.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=tp.weight_decay)
    warm = int(math.ceil(tp.warmup_ratio * steps)) if tp.warmup_ratio < 1 else int(tp.warmup_ratio)
    sched = get_scheduler(tp.lr_scheduler, opt, num_warmup_steps=warm, num_training_steps=steps)  # as a policy run
    rng = np.random.default_rng(seed)
    model.interface.train()
    model.head.train()
    losses, t0 = [], time.time()
    bar = tqdm(range(steps), desc=f"probe layer {layer}", unit="step", disable=not show_progress, dynamic_ncols=True)
    for step in bar:
        idx = pool[rng.choice(len(pool), size=min(batch, len(pool)), replace=False)]
        model.noise_step = step
        head, _ = model.action_branch(
            cache.pack(idx, layer),
            cache.actions[idx],
            cache.action_mask[idx],
            cache.progress[idx],
            torch.as_tensor(idx, dtype=torch.long),
        )
        if not torch.isfinite(head.total):
            raise AQFError(f"the probe's loss became {float(head.total)} at step {step} (layer {layer})")
        opt.zero_grad(set_to_none=True)
        head.total.backward()
        torch.nn.utils.clip_grad_norm_(params, tp.max_grad_norm)
        opt.step()
        sched.step()
        losses.append(float(head.action))
        if step % 10 == 0:
            bar.set_postfix(loss=f"{np.mean(losses[-10:]):.3f}")
    bar.close()
    model.interface.eval()
    model.head.eval()
    return {
        "train_seconds": round(time.time() - t0, 1),
        "loss_first_50": float(np.mean(losses[:50])),
        "loss_last_50": float(np.mean(losses[-50:])),
    }


# --------------------------------------------------------------------------- the command
def resolve_layers(layers: list[int], num_layers: int) -> list[int]:
    """``backbone.hidden_layer`` values (negative from the end) as indices 0..num_layers, unique, in order."""
    from aqf.model.modeling_vla import hidden_state_index

    out = []
    for la in layers:
        la = hidden_state_index(la, num_layers)
        if la not in out:
            out.append(la)
    return out


def run_probe(
    cfg,
    data: str | Path,
    val: str | Path,
    out: str | Path,
    layers: list[int] | None = None,
    interfaces: list[str] | None = None,
    steps: int | None = None,
    show_progress: bool = True,
    command: str = "",
) -> dict:
    """The probe grid: every interface in ``interfaces`` (default: direct fusion and the Action
    QFormer) at every hidden layer in ``layers`` (default ``backbone.hidden_layer``), each trained for
    ``steps`` (default ``train.policy.steps``) on the cached features of ``data`` and scored on
    ``val``; writes ``OUT/probe.json`` and ``OUT/probe.md`` and returns the JSON's content."""
    from aqf.data.provenance import load_labeled_dataset
    from aqf.errors import check_choice
    from aqf.eval.open_loop import majority_direction, mean_chunk, open_loop_scores, row_templates
    from aqf.model.backbone import backbone_from_config
    from aqf.model.interfaces import interface_names
    from aqf.model.modeling_vla import NavVLA
    from aqf.model.policy_data import check_policy_table

    source = Path(str(cfg.backbone.source))
    if not (source / "config.json").is_file():
        raise AQFError(
            f"the probe needs a pretrained backbone folder (--backbone RUN/backbone/backbone), got "
            f"backbone.source = '{cfg.backbone.source}': a frozen random backbone has nothing to probe"
        )
    interfaces = list(interfaces or ("direct_fusion", "action_qformer"))
    for name in interfaces:
        check_choice("interface", name, interface_names())
    tp = cfg.train.policy
    steps = int(steps or tp.steps)
    out = ensure_writable_dir(out)
    tables = {}
    for split, path in (("train", data), ("val", val)):
        t, _ = load_labeled_dataset(path, cfg.data)
        check_policy_table(t, str(path))
        tables[split] = t
    bb = backbone_from_config(cfg.backbone, seed=cfg.seed)
    n_layers = int(bb.model.config.text_config.num_hidden_layers)
    layers = resolve_layers(list(layers) if layers else [cfg.backbone.hidden_layer], n_layers)
    caching = NavVLA(bb, cfg.policy, "action_update_blocked", cfg.backbone, seed=cfg.seed)
    fingerprint = backbone_fingerprint(source)
    caches, cache_dir = {}, out / "cache"
    cache_dir.mkdir(exist_ok=True)
    t0 = time.time()
    for split, t in tables.items():
        meta = {
            "format": CACHE_FORMAT,
            "backbone": fingerprint,
            "data": str(Path(data if split == "train" else val).resolve()),
            "rows": len(t),
            "layers": layers,
            "max_pixels": cfg.backbone.max_pixels,
            "include_boundaries": cfg.backbone.include_boundaries,
        }
        c = load_cache(cache_dir / f"{split}.safetensors", meta)
        if c is None:
            c = cache_features(caching, t, layers, show_progress=show_progress)
            save_cache(c, cache_dir / f"{split}.safetensors", meta)
        caches[split] = c
    cache_s = round(time.time() - t0, 1)
    chunk, majority = mean_chunk(tables["train"]), majority_direction(tables["train"])
    val_templates = row_templates(tables["val"], list(range(len(tables["val"]))))
    runs = []
    for name in interfaces:
        c = copy.deepcopy(cfg)
        c.policy.interface = name
        per_device, accum = c.train.policy.batch_for(name)
        for la in layers:
            torch.manual_seed(cfg.seed)  # the same initial interface and head at every layer
            model = NavVLA(bb, c.policy, "action_update_blocked", c.backbone, seed=cfg.seed)
            lr = tp.lr * tp.action_lr_scale
            fit = train_on_cache(model, caches["train"], la, steps, per_device * accum, lr, cfg.seed, tp, show_progress)
            with torch.no_grad():
                scores = open_loop_scores(
                    model, caches["val"].batches(la, 16), cfg.seed, chunk, majority, groups=val_templates
                )
            runs.append(
                {
                    "interface": name,
                    "hidden_layer": la,
                    "d_model": int(c.policy.interface_config.d_model),
                    "visual_source": c.policy.interface_config.visual_source,
                    "image_position": c.policy.interface_config.image_position,
                    "steps": steps,
                    "batch": per_device * accum,
                    "lr": lr,
                    **fit,
                    "val": scores,
                }
            )
    res = {
        "command": command,
        "backbone": str(source),
        "backbone_sha256": fingerprint,
        "data": {"train": str(Path(data).resolve()), "val": str(Path(val).resolve())},
        "rows": {k: len(v) for k, v in caches.items()},
        "layers_of_backbone": n_layers,
        "cache_seconds": cache_s,
        "seed": cfg.seed,
        "runs": runs,
    }
    atomic_write_json(out / "probe.json", res)
    from aqf.io import atomic_write_text

    atomic_write_text(out / "probe.md", probe_markdown(res))
    return res


def probe_markdown(res: dict) -> str:
    """The probe table: one row per interface and hidden layer, with the trivial baselines."""
    from aqf.analysis.report import format_or_na
    from aqf.eval.tables import markdown_table

    rows = []
    for r in res["runs"]:
        v, lr = r["val"], r["val"].get("left_right", {})
        rows.append(
            [
                r["interface"],
                str(r["hidden_layer"]),
                str(r["d_model"]),
                r.get("image_position", "none"),
                f"{r['loss_last_50']:.3f}",
                format_or_na(v.get("direction_agreement"), ".1%"),
                format_or_na(v.get("majority_direction_baseline_agreement"), ".1%"),
                format_or_na(v.get("ade_m"), ".3f"),
                format_or_na(v.get("mean_chunk_baseline_ade_m"), ".3f"),
                format_or_na(lr.get("action", {}).get("probe_accuracy"), ".1%"),
                format_or_na(lr.get("action_repr", {}).get("probe_accuracy"), ".1%"),
                format_or_na(lr.get("action", {}).get("cosine"), ".3f"),
                format_or_na(lr.get("action", {}).get("centred_cosine"), ".3f"),
                f"{r['train_seconds']}",
            ]
        )
    lr_rows = next((r["val"]["left_right"]["rows"] for r in res["runs"] if r["val"].get("left_right")), None)
    head = (
        f"# Frozen-feature probe\n\nBackbone `{res['backbone']}` (frozen; {res['layers_of_backbone']} layers, "
        f"hidden layer 0 = the embeddings); {res['rows']['train']} training rows, {res['rows']['val']} held-out "
        f"rows; features cached in {res['cache_seconds']} s. Interface + head trained from scratch on the cache "
        "with the policy's denoising loss; open loop on the held-out rows with the labeled instruction "
        "(medoid of the sampled chunks). Baselines: always the training rows' majority direction, always "
        "their mean chunk."
        + (
            f" Left-right measures on {lr_rows['left']} / {lr_rows['right']} explicit-left / right rows "
            f"(centred on {lr_rows['neutral']} move-forward rows); probe = cross-validated linear probe, chance 50%."
            if lr_rows
            else ""
        )
    )
    table = markdown_table(
        [
            "Interface",
            "Hidden layer",
            "d_model",
            "Image position",
            "Final loss",
            "Direction agreement",
            "Majority",
            "ADE (m)",
            "Mean-chunk ADE",
            "L/R probe, Action",
            "L/R probe, Action Repr.",
            "L/R cosine, Action",
            "Centred cosine, Action",
            "Train s",
        ],
        rows,
    )
    return head + "\n\n" + table + "\n" + _by_template_markdown(res["runs"])


def _by_template_markdown(runs: list[dict]) -> str:
    """Direction agreement per label template (rows with motion), one column per probe run."""
    from aqf.eval.tables import markdown_table

    groups = [r["val"].get("direction_agreement_by_template") or {} for r in runs]
    templates = sorted({t for g in groups for t in g})
    if not templates:
        return ""
    cols = [f"{r['interface']}, layer {r['hidden_layer']}, {r.get('image_position', 'none')}" for r in runs]
    rows = []
    for t in templates:
        n = next(g[t]["rows"] for g in groups if t in g)
        rows.append([t, str(n)] + [f"{100 * g[t]['direction_agreement']:.1f}%" if t in g else "n/a" for g in groups])
    return "\nBy label template:\n\n" + markdown_table(["Template", "Rows"] + cols, rows) + "\n"


__all__ = [
    "FeatureCache",
    "probe_markdown",
    "run_probe",
    "backbone_fingerprint",
    "cache_features",
    "load_cache",
    "save_cache",
    "train_on_cache",
]
