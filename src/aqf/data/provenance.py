"""Which labeling made a dataset, and the check that a run uses data labeled the way it is configured.

A dataset's manifest records ``labeling``: the labeling version (``LABELING_VERSION``) and every
setting that decides what a row's instruction is (labeler rules, motion thresholds, sampling, the
episode mix). A training run compares it with its own configuration and refuses data made
differently, naming the settings that differ; nothing is written before the check.
"""

from __future__ import annotations

import dataclasses

from aqf.data.configuration_data import LABELING_VERSION, DataConfig
from aqf.errors import AQFError

# settings of the labeler that do not change its output (the chat endpoint's address and key)
_NOT_LABELING = ("endpoint", "api_key_env", "timeout_s")


def labeling_identity(data: DataConfig) -> dict:
    """What decides the instructions of a dataset made with ``data``."""
    lab = {k: v for k, v in dataclasses.asdict(data.labeler).items() if k not in _NOT_LABELING}
    return {
        "version": LABELING_VERSION,
        "labeler": lab,
        "motion": dataclasses.asdict(data.motion),
        "sampling": dataclasses.asdict(data.sampling),
        "episodes": dataclasses.asdict(data.episodes),
    }


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and k != "scenarios":
            out.update(_flatten(v, key + "."))
        else:
            out[key] = list(v) if isinstance(v, tuple) else v
    return out


class LabelingMismatchError(AQFError):
    """A dataset was labeled differently from what the run is configured for."""


def check_labeling(manifest: dict | None, data: DataConfig, where: str) -> None:
    """Raises :class:`LabelingMismatchError` when the dataset at ``where`` (its ``manifest``) was not
    labeled with ``data``'s labeling. Imported datasets (``source`` set) carry their own labels and
    are accepted."""
    ident = (manifest or {}).get("identity", {})
    if manifest is None or ident.get("source"):
        return
    have = ident.get("labeling")
    want = labeling_identity(data)
    if have is None:
        raise LabelingMismatchError(
            f"dataset '{where}' was made with labeling version 1 (long ObjectNav episodes, 8-step labels), but this "
            f"run is configured for labeling version {LABELING_VERSION}; regenerate it with `aqf data generate` "
            f"(or set the data.* settings it was made with)"
        )
    a, b = _flatten(have), _flatten(want)
    diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    if diff:
        shown = ", ".join(f"{k} (dataset {a.get(k)!r}, run {b.get(k)!r})" for k in diff[:6])
        more = f" and {len(diff) - 6} more" if len(diff) > 6 else ""
        raise LabelingMismatchError(
            f"dataset '{where}' was labeled differently from this run's configuration: "
            f"{shown}{more}; regenerate it or pass the matching --set data.* overrides"
        )


def load_labeled_dataset(path, data: DataConfig):
    """(table, manifest) of the dataset folder ``path`` after :func:`check_labeling` against ``data``:
    how the trainers and evaluators open data."""
    from aqf.data.store import load_dataset_dir

    table, manifest = load_dataset_dir(path, max_abs_action=data.dataset.max_abs_action)
    check_labeling(manifest, data, str(path))
    return table, manifest
