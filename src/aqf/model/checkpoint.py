"""Policy checkpoints: one folder that evaluation loads with one call.

Layout of a policy folder ``DIR``::

    DIR/aqf_policy.json        what it is: format, interface, routing, step; ``model`` - the config
                               sections that rebuild the network (seed, backbone, policy with its
                               interface and head); ``provenance`` - how it was made (code version,
                               preset, the simulator and data settings of its training world, the
                               training settings, training time)
    DIR/backbone/              the backbone as a standard HF Qwen2.5-VL folder (weights, tokenizer,
                               image processor)
    DIR/action.safetensors     interface + policy head weights
    DIR/README.md              the model card (:mod:`aqf.model.model_card`), with open_loop.json /
                               closed_loop.json beside it once those numbers are known

Every file is written to a temporary name and renamed, and ``aqf_policy.json`` goes last, so a
folder with a readable ``aqf_policy.json`` is complete.

Evaluation, analysis and study settings are not part of a policy: they belong to whoever evaluates
it (``aqf eval ... --preset``, or the preset named in its provenance). Format version 1 stored the
whole run config; :func:`read_policy_meta` reads such folders as version 2 (:func:`upgrade_meta`) and
``aqf policy migrate DIR`` rewrites them in place.
"""

from __future__ import annotations

import copy
import json
import shutil
import subprocess
from pathlib import Path

import torch

from aqf.errors import AQFError
from aqf.io import atomic_path, atomic_write_json, ensure_writable_dir

POLICY_FORMAT = "aqf-policy"
POLICY_FORMAT_VERSION = 2
META = "aqf_policy.json"
ACTION_WEIGHTS = "action.safetensors"
# the AQFConfig fields a policy folder keeps, and why
MODEL_FIELDS = ("seed", "backbone", "policy")  # rebuild the network (the seed also seeds its sampling noise)
PROVENANCE_FIELDS = ("preset", "sim", "data", "train")  # the training world, its data and the training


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
    save_backbone(Backbone(model.backbone, model.processor, "policy"), tmp, model.backbone_cfg)
    shutil.rmtree(out / "backbone", ignore_errors=True)
    tmp.rename(out / "backbone")
    with atomic_path(out / ACTION_WEIGHTS) as p:
        save_file(_action_state(model), str(p), metadata={"format": "pt"})
    tree = to_dict(cfg)
    meta = {
        "format": POLICY_FORMAT,
        "format_version": POLICY_FORMAT_VERSION,
        "interface": cfg.policy.interface,
        "routing": model.routing.name,
        "step": step,
        "model": {k: tree[k] for k in MODEL_FIELDS},
        "provenance": {"code_version": code_version(), **{k: tree[k] for k in PROVENANCE_FIELDS}, **(extra or {})},
    }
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
    if int(meta.get("format_version", 0)) < 2:
        meta = upgrade_meta(meta, f)
    for name in ("interface", "routing", "model", "provenance"):
        if name not in meta:
            raise AQFError(f"policy metadata '{f}' lacks '{name}'")
    missing = [k for k in MODEL_FIELDS if k not in meta["model"]]
    if missing:
        raise AQFError(f"policy metadata '{f}' lacks model.{missing[0]}")
    return meta


def upgrade_meta(meta: dict, where: str | Path = META) -> dict:
    """A format-1 metadata dict (the whole run config under ``config``) as format 2: the model
    sections and the provenance are kept; the evaluation, analysis and study settings are dropped
    (evaluation takes its own). Every other key (step, code version, training time) is kept."""
    if not isinstance(meta.get("config"), dict):
        raise AQFError(f"policy metadata '{where}' (format version 1) lacks 'config'")
    cfg = meta["config"]
    missing = [k for k in MODEL_FIELDS if k not in cfg]
    if missing:
        raise AQFError(f"policy metadata '{where}' (format version 1) lacks config.{missing[0]}")
    top = ("format", "format_version", "interface", "routing", "step", "config", "code_version")
    return {
        "format": POLICY_FORMAT,
        "format_version": POLICY_FORMAT_VERSION,
        **{k: meta[k] for k in ("interface", "routing", "step") if k in meta},
        "model": {k: cfg[k] for k in MODEL_FIELDS},
        "provenance": {
            "code_version": meta.get("code_version", {}),
            **{k: cfg[k] for k in PROVENANCE_FIELDS if k in cfg},
            **{k: v for k, v in meta.items() if k not in top},
            "upgraded_from_format": int(meta.get("format_version", 1)),
        },
    }


def migrate_policy(path: str | Path) -> bool:
    """Rewrites a format-1 policy folder's metadata as format 2 (the old file is kept beside it as
    ``aqf_policy.v1.json``); False when it already is format 2. Weights are untouched."""
    p = Path(path)
    old = json.loads((p / META).read_text()) if (p / META).is_file() else None
    meta = read_policy_meta(p)  # validates (and upgrades) before anything is written
    if old is None or int(old.get("format_version", 0)) >= 2:
        return False
    atomic_write_json(p / "aqf_policy.v1.json", old)
    atomic_write_json(p / META, meta)
    return True


def model_config_tree(meta: dict, base: dict | None = None) -> dict:
    """A config tree (for :func:`aqf.typed_config.from_dict` with ``AQFConfig``) holding ``base``
    (default: empty, i.e. the dataclass defaults) with the policy's model sections and the
    provenance's training world (``preset``, ``sim``, ``data``, ``train``) laid over it."""
    tree = copy.deepcopy(base or {})
    prov = meta.get("provenance", {})
    tree.update({k: copy.deepcopy(prov[k]) for k in PROVENANCE_FIELDS if k in prov})
    tree.update(copy.deepcopy(meta["model"]))
    return tree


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
