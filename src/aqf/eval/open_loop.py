"""The open-loop report of a policy on held-out rows (oracle instruction teacher-forced): how far
its representative trajectory lies from the expert's, whether their directions agree, the trivial
baselines beside them, and the left-right separation of its representations. Used by ``aqf train
policy`` (``RUN/metrics.json``), ``aqf eval open-loop`` (:mod:`aqf.eval.open_loop_report`) and the
frozen-feature probe (:mod:`aqf.train.feature_probe`)."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import torch

from aqf.data.semantics import SIDED_TEMPLATES, trajectory_direction
from aqf.model.policy import representative_index
from aqf.model.sequence import SequenceBuilder


@torch.no_grad()
def evaluate_open_loop(
    model,
    builder: SequenceBuilder,
    table,
    rows: int,
    seed: int,
    mean_chunk: np.ndarray | None = None,
    batch: int = 16,
    majority: str | None = None,
    progress=None,
) -> dict:
    """Open-loop report on ``rows`` held-out rows of ``table`` (drawn by ``seed``) with the labeled
    (oracle) instruction teacher-forced through ``model``'s backbone: :func:`open_loop_scores`.
    ``progress(n)``, when given, is called with each batch's row count."""
    from aqf.model.policy_data import PolicyCollator, PolicyDataset

    model.eval()
    n = min(rows, len(table))
    idx = np.random.default_rng(seed).choice(len(table), size=n, replace=False).tolist()
    ds = PolicyDataset(table, builder)
    coll = PolicyCollator(builder)
    classes = separation_classes(table, idx)
    templates = row_templates(table, idx)
    episodes = row_episodes(table, idx)

    def batches():
        for s in range(0, n, batch):
            b = coll([ds[i] for i in idx[s : s + batch]])
            yield model.encode(b), b["actions"], b["action_mask"], classes[s : s + batch]
            if progress is not None:
                progress(len(b["actions"]))

    return {"rows": int(n), **open_loop_scores(model, batches(), seed, mean_chunk, majority, templates, episodes)}


def row_episodes(table, idx: list[int]) -> list[str | None]:
    """The episode each of rows ``idx`` of ``table`` comes from (all None without ``episode_id``):
    the rows of one episode share its scene and path, so they are one cluster for the intervals."""
    if "episode_id" not in set(getattr(table, "column_names", ())):
        return [None] * len(idx)
    cols = table.select_columns(["episode_id"])
    return [cols[int(i)]["episode_id"] for i in idx]


def row_templates(table, idx: list[int]) -> list[str | None]:
    """The label template of rows ``idx`` of ``table`` (all None when it has no ``template`` column)."""
    if "template" not in set(getattr(table, "column_names", ())):
        return [None] * len(idx)
    cols = table.select_columns(["template"])
    return [cols[int(i)]["template"] for i in idx]


@torch.no_grad()
def open_loop_scores(
    model,
    batches: Iterable[tuple],
    seed: int,
    mean_chunk: np.ndarray | None = None,
    majority: str | None = None,
    groups: list[str | None] | None = None,
    episodes: list[str | None] | None = None,
) -> dict:
    """Scores of ``model``'s interface and head on ``batches`` of (parse_pack, actions (B, H, 4),
    action_mask (B, H), separation classes): the representative (medoid) of ``num_samples``
    sampled chunks against the expert's chunk — ADE/FDE over valid steps (metres), best-of-N ADE,
    and whether their directions agree (:func:`~aqf.data.semantics.trajectory_direction`).
    ``mean_chunk`` (H, 4), the training rows' mean chunk, gives a constant-prediction baseline ADE;
    ``majority``, the training rows' most common direction, the direction agreement of always
    answering it. ``left_right`` (when the rows hold at least 2 explicit-left and 2 explicit-right
    labels): the left-right separation at Action (the medoid), Action Repr., Instr. Repr. and Img.
    Repr. (:func:`left_right_separation_report`). ``groups``, one label per row in batch order
    (e.g. the label template), adds ``direction_agreement_by_template``: rows with motion and
    agreement per label. ``episodes``, the source episode of each row in batch order, adds
    ``direction_agreement_clusters`` and ``majority_direction_baseline_clusters``: ``[k, n]`` per
    episode, for intervals over episodes. The sampling noise comes from ``seed``."""
    gen = torch.Generator().manual_seed(int(seed))
    ade, fde, min_ade, agree, base, base_dir, counted = [], [], [], [], [], [], 0
    levels: dict[str, list[np.ndarray]] = {lv: [] for lv in SEPARATION_LEVELS}
    classes: list[str | None] = []
    by_group: dict[str, list[bool]] = {}
    by_episode: dict[str, list[int]] = {}  # episode -> [agree, majority agrees, rows]
    row = -1
    for pack, gt, mask, cls in batches:
        iface = model.interface(pack)
        samples = model.sample_from_latent(iface.z, generator=gen)  # (B, N, H, 4)
        rep = samples[torch.arange(len(samples)), representative_index(samples, mask)]
        for lv, x in zip(SEPARATION_LEVELS, (rep, iface.z, iface.instruction_repr, iface.image_repr)):
            levels[lv].append(x.flatten(1).float().numpy())
        classes += list(cls)
        for k in range(len(gt)):
            row += 1
            m = mask[k].numpy()
            if not m.any():
                continue
            counted += 1
            err = (rep[k, :, :2] - gt[k, :, :2]).norm(dim=-1).numpy()[m]
            ade.append(err.mean())
            fde.append(err[-1])
            all_err = (samples[k, :, :, :2] - gt[k, None, :, :2]).norm(dim=-1).numpy()[:, m].mean(-1)
            min_ade.append(all_err.min())
            truth = trajectory_direction(gt[k].numpy(), m)
            agree.append(trajectory_direction(rep[k].numpy(), m) == truth)
            if groups is not None and groups[row] is not None:
                by_group.setdefault(groups[row], []).append(agree[-1])
            base_dir.append(truth == majority)
            if episodes is not None and episodes[row] is not None:
                c = by_episode.setdefault(episodes[row], [0, 0, 0])
                c[0], c[1], c[2] = c[0] + bool(agree[-1]), c[1] + bool(base_dir[-1]), c[2] + 1
            if mean_chunk is not None:
                base.append(np.linalg.norm(mean_chunk[:, :2] - gt[k, :, :2].numpy(), axis=-1)[m].mean())
    res = {
        "rows_with_motion": counted,
        "num_samples": int(model.cfg.head.num_samples),
        "sampler": model.cfg.head.sampler,
        "inference_steps": int(model.cfg.head.inference_steps),
    }
    if counted:
        res.update(
            {
                "ade_m": float(np.mean(ade)),
                "fde_m": float(np.mean(fde)),
                "min_ade_m": float(np.mean(min_ade)),
                "direction_agreement": float(np.mean(agree)),
            }
        )
        if base:
            res["mean_chunk_baseline_ade_m"] = float(np.mean(base))
        if majority is not None:
            res["majority_direction"] = majority
            res["majority_direction_baseline_agreement"] = float(np.mean(base_dir))
    if by_episode:
        res["direction_agreement_clusters"] = [[c[0], c[2]] for c in by_episode.values()]
        if majority is not None:
            res["majority_direction_baseline_clusters"] = [[c[1], c[2]] for c in by_episode.values()]
    if by_group:
        res["direction_agreement_by_template"] = {
            g: {"rows": len(v), "direction_agreement": float(np.mean(v))} for g, v in sorted(by_group.items())
        }
    if classes:
        sep = left_right_separation_report({lv: np.concatenate(v) for lv, v in levels.items()}, classes, seed)
        if sep:
            res["left_right"] = sep
    return res


SEPARATION_LEVELS = ("action", "action_repr", "instr_repr", "img_repr")


def separation_class(row: dict) -> str | None:
    """ "left" / "right" for a row whose label is an explicit sided motion instruction, "neutral" for
    "move forward", None otherwise (the classes of the left-right separation)."""
    if row["template"] in SIDED_TEMPLATES and row["direction"] in ("left", "right"):
        return row["direction"]
    return "neutral" if row["template"] == "move_forward" else None


def separation_classes(table, idx: list[int]) -> list[str | None]:
    """:func:`separation_class` of rows ``idx`` of ``table`` (all None when it has no labels)."""
    if not {"template", "direction"} <= set(getattr(table, "column_names", ())):
        return [None] * len(idx)
    cols = table.select_columns(["template", "direction"])
    return [separation_class(cols[int(i)]) for i in idx]


def left_right_separation_report(features: dict[str, np.ndarray], classes: list[str | None], seed: int) -> dict:
    """Left vs right at each level of ``features`` (level -> (rows, d)), the rows labelled by
    ``classes``: :func:`~aqf.analysis.measures.left_right_separation` per level, with the row
    counts; empty when either side has fewer than 2 rows."""
    from aqf.analysis.measures import left_right_separation

    c = np.asarray([x or "" for x in classes])
    counts = {k: int((c == k).sum()) for k in ("left", "right", "neutral")}
    if min(counts["left"], counts["right"]) < 2:
        return {}
    out: dict = {"rows": counts}
    for lv, x in features.items():
        out[lv] = left_right_separation(x[c == "left"], x[c == "right"], x[c == "neutral"], seed)
    return out


def majority_direction(table, limit: int = 4096) -> str | None:
    """The most common expert-chunk direction among the first ``limit`` rows with motion (None: none)."""
    from collections import Counter

    rows = table.select(range(min(limit, len(table))))
    a, m = np.asarray(rows["actions"], dtype=np.float64), np.asarray(rows["mask"], dtype=bool)
    counts = Counter(trajectory_direction(a[i], m[i]) for i in range(len(a)) if m[i].any())
    return counts.most_common(1)[0][0] if counts else None


def mean_chunk(table, limit: int = 4096) -> np.ndarray:
    n = min(limit, len(table))
    rows = table.select(range(n))
    a = np.asarray(rows["actions"], dtype=np.float64)
    m = np.asarray(rows["mask"], dtype=bool)
    w = m[..., None].astype(np.float64)
    return (a * w).sum(0) / np.maximum(w.sum(0), 1.0)
