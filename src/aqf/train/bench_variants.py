"""One change at a time against the configured policy-training step (``aqf bench train``'s
``step_variants``): what buys step time on this machine.

Every variant times the same optimizer step as ``aqf bench train`` (the joint objective at
r = 0.5, the preset's micro-batch x accumulation, forward + backward + clipping + AdamW) on the
Action QFormer with one change; all variants run in turn for ``repeats`` rounds, so a drift of the
machine's speed hits each alike, and each reports its median step time and the median over rounds
of its **speedup** (the configured step's time over the variant's, same round; > 1 is faster).

Variants (``name``: what changes, and whether it changes the training itself):

* ``threads=N``: torch's intra-op threads (not the result);
* ``micro_batch=N``: the same 16 samples split as N x (16 / N) (the gradient, up to rounding);
* ``noise_draws=K``: K (noise, step) draws per sample instead of the preset's (the loss's variance);
* ``vision_frozen``: no gradient into the vision tower (the ``vision_encoder_frozen`` routing);
* ``action_update_blocked``: the reference routing (no action gradient into the backbone);
* ``cached_features``: interface + head trained on a frozen backbone's cached parse_pack (what
  ``aqf probe interface`` does; valid only where the backbone receives no gradient at all);
* ``compile``: ``torch.compile`` of the interface and the denoiser only (not the result);
* ``compile=all``: ``torch.compile`` of the language model, the fixed-grid vision tower, the
  interface and the denoiser as ``train.policy.compile`` runs it with its default
  ``compile_parts`` (``compile_for_training``; not the result);
* ``compile=PART+PART``: exactly those parts compiled, the others eager (names of
  ``train.policy.compile_parts``: language_model, interface, denoiser, vision_tower; not the
  result). Each variant's ``first_step_s`` is its warm-up step's time, the compiling included;
* ``eager``: the step without compiled graphs (``torch.compiler`` stance ``force_eager``; the
  configured step where ``train.policy.compile`` is off; not the result);
* ``vision_runner=tower``: the vision tower's own forward (one attention call per window and
  frame) instead of the batched fixed-grid graph (``backbone.vision_runner``; not the result);
* ``adamw=foreach``: torch's default (unfused) AdamW instead of the fused kernel (not the result);
* ``encode_rows``: the step also encodes its rows (image processor + tokenizer + collation), as a
  data loader without ``train.policy.encode_cache_mb`` does on every access (not the result);
* ``system_prompt=on`` / ``system_prompt=off``: every sequence with the default system turn
  (``"You are a navigation assistant."``, 11 tokens) or without it (``backbone.system_prompt``
  empty, as the tiny and study presets run); the language model sees other inputs, so this changes
  the training (the batches are encoded anew for it).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import statistics
import time

import torch

from aqf.model.bench import median_time
from aqf.model.configuration_backbone import DEFAULT_SYSTEM_PROMPT
from aqf.model.routing import GradientRouting
from aqf.train.hf import adamw

VARIANTS = (
    "as_configured",
    "threads=1",
    "micro_batch=16",
    "micro_batch=8",
    "micro_batch=4",
    "noise_draws=4",
    "noise_draws=1",
    "vision_frozen",
    "action_update_blocked",
    "cached_features",
    "compile",
    "compile=all",
    "compile=language_model",
    "compile=vision_tower",
    "compile=language_model+vision_tower",
    "eager",
    "vision_runner=tower",
    "adamw=foreach",
    "encode_rows",
    "system_prompt=on",
    "system_prompt=off",
)


def is_variant(name: str) -> bool:
    """Whether ``name`` is a variant :func:`step_variants` can time: one of :data:`VARIANTS`, or
    ``compile=`` with a '+'-separated list of compile parts."""
    from aqf.errors import ConfigError
    from aqf.model.compiled import check_compile_parts

    if name in VARIANTS:
        return True
    key, _, value = name.partition("=")
    if key != "compile" or not value:
        return False
    try:
        check_compile_parts(value.split("+"))
    except ConfigError:
        return False
    return True


@contextlib.contextmanager
def _variant(model, name: str, grid: torch.Tensor | None = None):
    """Applies one change to ``model`` (restored on exit; ``grid``: the batches' ``image_grid_thw``,
    for the fixed-grid tower's compilation); yields the step's micro-batch size or None."""
    threads, draws, routing = torch.get_num_threads(), model.cfg.head.noise_draws, model.routing
    vision = [p for _, p in model.parameter_groups()["vision_encoder"] if p.requires_grad]
    backbone_cfg = model.backbone_cfg
    restore_compile = None  # a compile variant's way back
    micro = None
    try:
        key, _, value = name.partition("=")
        if key == "threads":
            torch.set_num_threads(int(value))
        elif key == "micro_batch":
            micro = int(value)
        elif key == "noise_draws":
            model.cfg.head.noise_draws = int(value)
        elif key == "vision_frozen":
            for p in vision:
                p.requires_grad_(False)
        elif key == "action_update_blocked":
            model.routing = GradientRouting.from_name("action_update_blocked")
        elif key == "compile":  # exactly these parts compiled (the rest eager), restored on exit
            from aqf.model.compiled import COMPILE_PARTS, check_compile_parts, compile_for_training

            if value == "all":  # what train.policy.compile runs with its default parts
                parts = COMPILE_PARTS
            elif value:
                if not is_variant(name):
                    raise ValueError(f"unknown training-step variant '{name}'")
                parts = check_compile_parts(value.split("+"))
            else:  # the bare variant: the action side only
                parts = ("interface", "denoiser")
            if grid is not None:
                model.shared_grid_encoder(grid, "cpu")  # built now: compiled with the rest
            restore_compile = compile_for_training(model, parts)[1]
        elif key == "vision_runner":
            model.backbone_cfg = dataclasses.replace(backbone_cfg, vision_runner=value)
        elif key == "system_prompt":
            if value not in ("on", "off"):
                raise ValueError(f"unknown training-step variant '{name}'")
            text = DEFAULT_SYSTEM_PROMPT if value == "on" else ""
            model.backbone_cfg = dataclasses.replace(backbone_cfg, system_prompt=text)
        elif key == "adamw" and value != "foreach":
            raise ValueError(f"unknown training-step variant '{name}'")
        elif key not in ("as_configured", "cached_features", "encode_rows", "adamw", "eager"):
            raise ValueError(f"unknown training-step variant '{name}'")
        yield micro
    finally:
        torch.set_num_threads(threads)
        model.cfg.head.noise_draws, model.routing = draws, routing
        for p in vision:
            p.requires_grad_(True)
        model.backbone_cfg = backbone_cfg
        if restore_compile is not None:  # the forward each part had before (eager, or configured)
            restore_compile()
            torch._dynamo.reset()


def _step_fn(model, name: str, batches: list[dict], max_grad_norm: float, lr: float, make_batches=None):
    """The optimizer step of one variant over ``batches`` (the micro-batches of one step);
    ``encode_rows`` re-makes them with ``make_batches`` inside the step."""
    params = [p for p in model.parameters() if p.requires_grad]
    if name == "cached_features":
        params = list(model.interface.parameters()) + list(model.head.parameters())
        with torch.no_grad():  # once and detached, like the probe's cache: no backbone backward
            packs = [model.encode(b) for b in batches]
    opt = torch.optim.AdamW(params, lr=lr) if name == "adamw=foreach" else adamw(params, lr=lr)

    def step():
        if name == "eager":
            with torch.compiler.set_stance("force_eager"):
                return configured_step()
        return configured_step()

    def configured_step():
        opt.zero_grad(set_to_none=True)
        n, a = len(batches[0]["sample_ids"]), len(batches)
        todo = make_batches(n, a, model.backbone_cfg) if name == "encode_rows" else batches
        for i, b in enumerate(todo):
            if name == "cached_features":
                head, _ = model.action_branch(packs[i], b["actions"], b["action_mask"], b["progress"], b["sample_ids"])
                loss = head.total
            else:
                loss = model(**b).loss
            (loss / len(batches)).backward()
        torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
        opt.step()

    return step


def step_variants(
    model, make_batches, micro: int, accum: int, steps: int, repeats: int, tp, names: tuple[str, ...] = VARIANTS
) -> dict:
    """Every variant in ``names`` (default :data:`VARIANTS`; ``as_configured`` is always timed) on
    ``model`` (an Action QFormer NavVLA in train mode, at r = 0.5), ``repeats`` rounds;
    ``make_batches(micro, accum, backbone_cfg)`` gives one step's micro-batches, encoded with
    ``backbone_cfg``'s sequence settings. Returns, per variant, ``step_s``
    (median), ``runs`` and ``speedup`` (median over rounds of the configured step's time over the
    variant's), or ``failed`` with the reason."""
    from tqdm import tqdm

    names = ("as_configured",) + tuple(v for v in names if v != "as_configured")
    state = copy.deepcopy(model.state_dict())  # every variant starts from the same weights
    runs: dict[str, list[float]] = {v: [] for v in names}
    first: dict[str, list[float]] = {v: [] for v in names}  # warm-up steps (compiling included)
    failed: dict[str, str] = {}
    # shown in a log file too: the variants run for minutes (a bar hidden off a terminal showed nothing)
    bar = tqdm(total=repeats * len(names), desc="training-step variants", unit="variant", disable=False)
    for _ in range(repeats):
        for v in names:
            bar.update(1)
            if v in failed:
                continue
            model.load_state_dict(state)
            try:
                grid = make_batches(micro, 1, model.backbone_cfg)[0]["image_grid_thw"]
                with _variant(model, v, grid) as m:
                    n = m or micro
                    # encoded with the variant's sequence settings (system_prompt=...)
                    batches = make_batches(n, max(1, micro * accum // n), model.backbone_cfg)
                    step = _step_fn(model, v, batches, tp.max_grad_norm, tp.lr, make_batches)
                    t = time.perf_counter()
                    step()  # warm-up (and any compilation)
                    first[v].append(time.perf_counter() - t)
                    runs[v].append(median_time(step, steps))
            except Exception as exc:  # noqa: BLE001 - e.g. torch.compile without a C compiler
                failed[v] = f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}"
    bar.close()
    model.load_state_dict(state)
    model.zero_grad(set_to_none=True)  # no variant's gradients left behind
    base = runs["as_configured"]
    table: dict = {}
    for v in names:
        if v in failed:
            table[v] = {"failed": failed[v]}
            continue
        table[v] = {
            "step_s": statistics.median(runs[v]),
            "runs": runs[v],
            # the first round compiles (from Inductor's cache where it holds the graphs); later
            # rounds of a compile variant reuse it
            "first_step_s": first[v],
            "speedup": statistics.median(b / r for r, b in zip(runs[v], base)),
        }
    return table


def variant_lines(table: dict) -> list[str]:
    """The variant table as aligned text rows (median step time and speedup over the configured step)."""
    lines = [
        "Action QFormer training step, one change at a time (speedup > 1: faster than configured;"
        " first: the first round's warm-up step, compiling included)"
    ]
    for v, row in table.items():
        if "failed" in row:
            lines.append(f"  {v:36s} failed: {row['failed']}")
        else:
            first = row.get("first_step_s") or [float("nan")]
            lines.append(f"  {v:36s} {row['step_s']:8.3f} s   x{row['speedup']:.2f}   first {first[0]:7.1f} s")
    return lines


__all__ = ["VARIANTS", "is_variant", "step_variants", "variant_lines"]
