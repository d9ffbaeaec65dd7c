"""Policy checkpoints: one folder that evaluation loads with one call.

Layout of a policy folder ``DIR``::

    DIR/aqf_policy.json        what it is: format, interface, routing, step, code version and the
                               full resolved config (``AQFConfig`` as a dict)
    DIR/backbone/              the backbone as a standard HF Qwen2.5-VL folder (weights, tokenizer,
                               image processor)
    DIR/action.safetensors     interface + policy head weights
    DIR/README.md              the model card (:mod:`aqf.model.model_card`), with open_loop.json /
                               closed_loop.json beside it once those numbers are known

Every file is written to a temporary name and renamed, and ``aqf_policy.json`` goes last, so a
folder with a readable ``aqf_policy.json`` is complete.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import torch

from aqf.errors import AQFError
from aqf.io import atomic_path, atomic_write_json, ensure_writable_dir

POLICY_FORMAT = "aqf-policy"
POLICY_FORMAT_VERSION = 1
META = "aqf_policy.json"
ACTION_WEIGHTS = "action.safetensors"


def code_version() -> dict:
    """The package version and, when run from a git checkout, its commit and whether it was dirty."""
    from aqf import __version__

    root = Path(__file__).resolve().parents[3]
    info = {"package": __version__, "commit": None, "dirty": None}
    try:
        info["commit"] = (
            subprocess.run(
                ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, check=True
            ).stdout.strip()
            or None
        )
        status = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout
        info["dirty"] = bool(status.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return info


def _action_state(model) -> dict[str, torch.Tensor]:
    sd = {f"interface.{k}": v for k, v in model.interface.state_dict().items()}
    sd.update({f"head.{k}": v for k, v in model.head.state_dict().items()})
    return {k: v.detach().contiguous().cpu() for k, v in sd.items()}


def save_policy(model, out: str | Path, cfg, step: int | None = None, extra: dict | None = None) -> Path:
    """Writes ``model`` (a :class:`~aqf.model.modeling_vla.NavVLA`) and its config ``cfg`` (AQFConfig)."""
    from safetensors.torch import save_file

    from aqf.model.backbone import Backbone, save_backbone
    from aqf.typed_config import to_dict

    out = ensure_writable_dir(out)
    (out / META).unlink(missing_ok=True)  # incomplete until the metadata is back
    tmp = out / ".backbone.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    save_backbone(Backbone(model.backbone, model.processor, "policy"), tmp)
    shutil.rmtree(out / "backbone", ignore_errors=True)
    tmp.rename(out / "backbone")
    with atomic_path(out / ACTION_WEIGHTS) as p:
        save_file(_action_state(model), str(p), metadata={"format": "pt"})
    meta = {
        "format": POLICY_FORMAT,
        "format_version": POLICY_FORMAT_VERSION,
        "interface": cfg.policy.interface,
        "routing": model.routing.name,
        "step": step,
        "code_version": code_version(),
        "config": to_dict(cfg),
    }
    meta.update(extra or {})
    atomic_write_json(out / META, meta)
    from aqf.model.model_card import write_model_card

    write_model_card(out, meta)
    return out


def read_policy_meta(path: str | Path) -> dict:
    """The metadata of a policy folder; anything that is not one is an error saying what it is."""
    p = Path(path)
    f = p / META
    if not p.is_dir():
        raise AQFError(f"policy checkpoint '{p}' is not a directory")
    if not f.is_file():
        hint = (
            " (it is a backbone folder; train a policy with `aqf train policy`)"
            if (p / "config.json").is_file()
            else " (a training run folder holds it under policy/ or checkpoints/checkpoint-N/)"
        )
        raise AQFError(f"'{p}' is not a policy checkpoint: no {META}{hint}")
    try:
        meta = json.loads(f.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise AQFError(f"policy metadata '{f}' is unreadable ({exc})") from None
    if meta.get("format") != POLICY_FORMAT:
        raise AQFError(f"'{f}' is not an {POLICY_FORMAT} file (format {meta.get('format')!r})")
    if int(meta.get("format_version", 0)) > POLICY_FORMAT_VERSION:
        raise AQFError(
            f"policy '{p}' has format version {meta['format_version']}; this code reads up to "
            f"{POLICY_FORMAT_VERSION} (update the package)"
        )
    for name in ("interface", "routing", "config"):
        if name not in meta:
            raise AQFError(f"policy metadata '{f}' lacks '{name}'")
    return meta


def load_action_weights(model, path: str | Path) -> None:
    """Loads interface + head weights into ``model``; a mismatch names the first differing tensors."""
    from safetensors.torch import load_file

    f = Path(path) / ACTION_WEIGHTS
    if not f.is_file():
        raise AQFError(f"policy checkpoint '{path}' has no {ACTION_WEIGHTS}")
    try:
        sd = load_file(str(f))
    except Exception as exc:  # safetensors raises its own error type (and OSError) on a bad file
        raise AQFError(
            f"'{f}' is corrupt or truncated ({type(exc).__name__}: {str(exc)[:200]}); "
            "re-save the policy or train it again"
        ) from None
    want = _action_state(model)
    missing = sorted(set(want) - set(sd))
    unexpected = sorted(set(sd) - set(want))
    shapes = [k for k in want if k in sd and tuple(sd[k].shape) != tuple(want[k].shape)]
    if missing or unexpected or shapes:
        raise AQFError(
            f"policy weights '{f}' do not fit this model (missing {missing[:3]}, unexpected "
            f"{unexpected[:3]}, shape mismatch {shapes[:3]}); was it saved from another interface or shape?"
        )
    model.interface.load_state_dict({k[len("interface.") :]: v for k, v in sd.items() if k.startswith("interface.")})
    model.head.load_state_dict({k[len("head.") :]: v for k, v in sd.items() if k.startswith("head.")})


def load_backbone_weights(model, path: str | Path) -> None:
    """Copies the backbone weights of a policy folder into ``model.backbone`` (for resuming)."""
    from transformers import Qwen2_5_VLForConditionalGeneration

    src = Qwen2_5_VLForConditionalGeneration.from_pretrained(str(Path(path) / "backbone"), dtype=model.backbone.dtype)
    missing, unexpected = model.backbone.load_state_dict(src.state_dict(), strict=False)
    if missing or unexpected:
        raise AQFError(
            f"backbone weights in '{path}' do not fit the model (missing {missing[:3]}, unexpected {unexpected[:3]})"
        )
