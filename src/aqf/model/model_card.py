"""The model card (``README.md``) every policy folder carries: what the policy is (interface,
routing, steps, backbone, data), how it was trained, and its measured numbers when known (open loop
from training, closed loop from ``aqf eval closed-loop``), with the Hugging Face Hub's YAML header so
that a pushed folder (``aqf policy push``) shows it as the repository's card."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from aqf.io import atomic_write_text

CARD = "README.md"
OPEN_LOOP = "open_loop.json"  # next to the card: the numbers the card shows, kept for a rewrite
CLOSED_LOOP = "closed_loop.json"


def _pct(x: Any) -> str:
    return "n/a" if x is None else f"{100 * float(x):.1f}%"


def _rate(r: dict) -> str:
    return f"{r['k']}/{r['n']} ({_pct(r['value'])}, 95% CI {_pct(r['lo'])}-{_pct(r['hi'])})"


def _dataset(d: dict | None) -> str:
    if not d:
        return "not recorded"
    ident = d.get("identity") or {}
    what = ", ".join(f"{k} {ident[k]}" for k in ("split", "episodes", "seed") if k in ident)
    return f"{d.get('train_rows', '?')} training rows of `{d.get('train')}`" + (f" ({what})" if what else "")


def render_card(meta: dict, open_loop: dict | None = None, closed_loop: dict | None = None) -> str:
    """The card text from a policy's metadata (``aqf_policy.json``) and the numbers known so far.

    ``open_loop``: :func:`aqf.train.train_policy.evaluate_open_loop`'s report; ``closed_loop``: an
    evaluation's ``results.json`` (its ``closed_loop`` mode -> scenario -> ``success`` rates)."""
    from aqf.model.interfaces.registry import display_name

    model, prov = meta.get("model", {}), meta.get("provenance", {})
    iface = meta.get("interface", "?")
    name = display_name(iface)
    head = model.get("policy", {}).get("head", {})
    bb = model.get("backbone", {})
    train = prov.get("train", {}).get("policy", {})
    version = prov.get("code_version", {})
    lines = [
        "---",
        "library_name: aqf",
        "pipeline_tag: robotics",
        "tags: [vision-language-action, navigation, diffusion-policy, qwen2.5-vl, action-qformer]",
        "---",
        "",
        f"# {name} navigation policy ({meta.get('routing')})",
        "",
        f"A vision-language-action navigation policy of the Action QFormer framework: a Qwen2.5-VL backbone "
        f"generates an intermediate instruction, the **{name}** interface turns its hidden states into a latent, "
        f"and a diffusion policy head samples {head.get('num_samples', '?')} local-frame trajectories of "
        f"{head.get('horizon', '?')} steps ({head.get('sampler', '?')}, {head.get('inference_steps', '?')} steps).",
        "",
        "| | |",
        "|---|---|",
        f"| interface | `{iface}` |",
        f"| gradient routing | `{meta.get('routing')}` |",
        f"| training steps | {meta.get('step')} |",
        f"| learning rate | {train.get('lr', '?')} (action side x{train.get('action_lr_scale', 1)}) |",
        f"| backbone | `{bb.get('source', '?')}`, hidden layer {bb.get('hidden_layer', '?')} |",
        f"| data | {_dataset(prov.get('dataset'))} |",
        f"| preset | `{prov.get('preset', '?')}`, seed {model.get('seed', '?')} |",
        f"| code | aqf {version.get('package', '?')}, commit {version.get('commit') or 'unknown'}"
        f"{' (dirty)' if version.get('dirty') else ''} |",
        "",
        "## Use",
        "",
        "```python",
        "from aqf.model.modeling_vla import NavVLA",
        "policy = NavVLA.from_pretrained(PATH_OR_REPO_ID)          # or: aqf serve --checkpoint PATH",
        "```",
        "",
        "## Measured",
        "",
    ]
    if open_loop:
        lines += [
            f"Open loop on {open_loop.get('rows')} held-out rows (oracle instruction teacher-forced, medoid of "
            f"{open_loop.get('num_samples')} samples): ADE {open_loop.get('ade_m', float('nan')):.3f} m, "
            f"FDE {open_loop.get('fde_m', float('nan')):.3f} m, direction agreement "
            f"{_pct(open_loop.get('direction_agreement'))}; always predicting the mean chunk: ADE "
            f"{open_loop.get('mean_chunk_baseline_ade_m', float('nan')):.3f} m"
            + (
                f"; always answering the training rows' most common direction "
                f"({open_loop['majority_direction']}): direction agreement "
                f"{_pct(open_loop.get('majority_direction_baseline_agreement'))}."
                if open_loop.get("majority_direction")
                else "."
            ),
            "",
        ]
    if closed_loop and closed_loop.get("closed_loop"):
        lines += [f"Closed loop ({closed_loop.get('domain', '?')} domain), task success:", ""]
        lines += ["| scenario | " + " | ".join(closed_loop["closed_loop"]) + " |"]
        lines += ["|---" * (1 + len(closed_loop["closed_loop"])) + "|"]
        scenarios = list(next(iter(closed_loop["closed_loop"].values())))
        for sc in scenarios:
            cells = [_rate(closed_loop["closed_loop"][m][sc]["success"]) for m in closed_loop["closed_loop"]]
            lines.append(f"| {sc} | " + " | ".join(cells) + " |")
        lines.append("")
    if not open_loop and not (closed_loop and closed_loop.get("closed_loop")):
        lines += ["Nothing measured yet (`aqf eval closed-loop --checkpoint PATH` adds the closed-loop table).", ""]
    return "\n".join(lines)


def write_model_card(
    policy_dir: str | Path, meta: dict, open_loop: dict | None = None, closed_loop: dict | None = None
) -> Path:
    """Writes ``DIR/README.md`` for a policy with metadata ``meta`` (its ``aqf_policy.json``); numbers
    given now are kept beside it (``open_loop.json``, ``closed_loop.json``) so a later call that adds
    the other kind keeps them."""
    from aqf.io import atomic_write_json

    d = Path(policy_dir)
    for name, value in ((OPEN_LOOP, open_loop), (CLOSED_LOOP, closed_loop)):
        if value is not None:
            atomic_write_json(d / name, value)
    known = {}
    for name in (OPEN_LOOP, CLOSED_LOOP):
        try:
            known[name] = json.loads((d / name).read_text())
        except (OSError, ValueError):
            known[name] = None
    return atomic_write_text(d / CARD, render_card(meta, known[OPEN_LOOP], known[CLOSED_LOOP]))
