"""Dataset statistics, the dataset card (README.md) and the sample grid (PNG).

The grid draws, for each sample, the frame with a top-down inset of the local frame (robot at the
bottom centre facing up, 1 px = 1 cm scaled to the inset; valid chunk steps filled, padded steps
hollow, visible objects as coloured dots at their bearing and distance) and the task and
instruction as caption. Everything reads only the dataset, so it works on imported data too.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from aqf.data.chunks import DEFAULT_HORIZON
from aqf.data.evidence import evidence_stats, format_share
from aqf.data.grammar import FAMILIES, TEMPLATES
from aqf.data.semantics import DIRECTIONS
from aqf.io import atomic_path, atomic_write_text
from aqf.sim.topdown import CATEGORY_COLORS

RARE_SHARE = 0.03
# Why a template can be rare in procedurally generated ObjectNav data; stated in the card when it is.
RARE_REASONS = {
    "go_around": "an obstacle must stand in the robot's way and the path swerve around it; the expert plans "
    "with clearance and furniture mostly stands along walls, so this is uncommon",
    "follow": "only apartments with a corridor (corridor_prob) or a long, narrow room have pathways",
    "go_through": "a chunk crosses a doorway only in the few seconds around a room change",
    "turn_around": "it happens once per episode at most, when the start faces away from the path",
    "arc": "the expert follows string-pulled polylines and turns near their vertices, so gradual arcs "
    "come mostly from recovery samples",
    "stop": "there is one stop sample per episode (its final pose)",
    "move_towards": "the goal must be visible, near and unambiguous",
}


def label_stats(table) -> dict:
    """Counts by template, family, direction, template x direction, sample kind, label source."""
    cols = table.select_columns(
        ["template", "family", "direction", "sample_kind", "label_source", "mask", "episode_id", "scene_id"]
    ).to_dict()
    n = len(cols["template"])
    masks = np.asarray(cols["mask"], dtype=bool).reshape(n, -1) if n else np.zeros((0, DEFAULT_HORIZON), bool)
    return {
        "rows": n,
        "episodes": len(set(cols["episode_id"])),
        "scenes": len(set(cols["scene_id"])),
        "template": dict(Counter(cols["template"])),
        "family": dict(Counter(cols["family"])),
        "direction": dict(Counter(cols["direction"])),
        "template_direction": dict(Counter(f"{t}|{d}" for t, d in zip(cols["template"], cols["direction"]))),
        "sample_kind": dict(Counter(cols["sample_kind"])),
        "label_source": dict(Counter(cols["label_source"])),
        "valid_step_fraction": float(masks.mean()) if n else 0.0,
        "fully_padded": int((~masks.any(axis=1)).sum()) if n else 0,
        "evidence": evidence_stats(table) if n and "visible_objects" in table.column_names else None,
        "scenario": dict(Counter(table["scenario"])) if n and "scenario" in table.column_names else {},
    }


def rare_templates(stats: dict) -> list[tuple[str, float]]:
    n = max(1, stats["rows"])
    return [(t, stats["template"].get(t, 0) / n) for t in TEMPLATES if stats["template"].get(t, 0) / n < RARE_SHARE]


def _table(rows: list[tuple], header: tuple[str, ...]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _evidence_section(stats: dict) -> str:
    ev = stats.get("evidence")
    if not ev:
        return ""
    scen = ", ".join(f"{k} {v}" for k, v in sorted(stats.get("scenario", {}).items()))
    return f"""## What the frame explains

- rows by scenario generator: {scen or "n/a"}
- goal visible in the frame (an instance of the task's category, >= `labeler.min_pixel_frac`): {format_share(ev["goal_visible_share"])} of the rows ({ev["goal_visible_rows"]})
- label / evidence agreement: of the {ev["lateral_goal_visible_rows"]} goal-visible rows whose label and goal side are both left / right / straight, {format_share(ev["label_evidence_agreement"])} have the label's direction equal to the goal's side
- majority direction: `{ev["majority_direction"]}` ({format_share(ev["majority_direction_share"])} of the rows; the baseline of the backbone's direction accuracy)
- perception rule (a perfect perceiver of the goal: visible within 1.5 m -> stop, visible -> its side, not in view -> `{ev["perception_rule_default"]}`): {format_share(ev["perception_rule_accuracy"])} direction accuracy, i.e. {100 * (ev["perception_rule_accuracy"] - ev["majority_direction_share"]):+.1f} points over the majority
"""


def card_markdown(stats: dict, identity: dict, extra: dict | None = None, grid_name: str = "samples.png") -> str:
    n = max(1, stats["rows"])
    pct = lambda c: f"{100.0 * c / n:.1f}%"  # noqa: E731
    t_rows = [(t, FAMILIES[t], stats["template"].get(t, 0), pct(stats["template"].get(t, 0))) for t in TEMPLATES]
    f_rows = [(f, stats["family"].get(f, 0), pct(stats["family"].get(f, 0))) for f in ("object", "motion")]
    d_rows = [
        (d, stats["direction"].get(d, 0), pct(stats["direction"].get(d, 0)))
        for d in DIRECTIONS + ("unresolved",)
        if d in DIRECTIONS or stats["direction"].get(d)
    ]
    td = stats["template_direction"]
    td_rows = [(t,) + tuple(td.get(f"{t}|{d}", 0) for d in DIRECTIONS) for t in TEMPLATES]
    rare = rare_templates(stats)
    rare_txt = (
        "\n".join(f"- `{t}`: {100 * s:.1f}% — {RARE_REASONS.get(t, 'rare in this geometry')}." for t, s in rare)
        or "- none: every template has at least 3% of the rows."
    )
    fam_low = [f for f in ("object", "motion") if stats["family"].get(f, 0) / n < RARE_SHARE]
    ident = "\n".join(f"- {k}: `{v}`" for k, v in identity.items())
    extra_txt = ""
    if extra:
        extra_txt = "\n## Generation\n\n" + "\n".join(f"- {k}: `{v}`" for k, v in extra.items()) + "\n"
    return f"""---
pretty_name: Action QFormer ObjectNav samples ({identity.get("split", "imported")})
task_categories:
- robotics
license: apache-2.0
---

# Action QFormer ObjectNav samples — `{identity.get("split", "imported")}`

Timestamp-level samples for vision-language-action training (paper §3.1): the current RGB frame,
the ObjectNav task text, a navigation instruction from the template grammar, an 8-step local-frame
future trajectory `actions[8, 4]` = (x forward, y left, cos dyaw, sin dyaw) with its validity
`mask[8]`, and progress-to-go. Load with `datasets.load_from_disk(<this folder>)`.

## Identity

{ident}

## Counts

- rows: {stats["rows"]}
- episodes: {stats["episodes"]}, scenes: {stats["scenes"]}
- sample kinds: {dict(sorted(stats["sample_kind"].items()))}
- label sources: {dict(sorted(stats["label_source"].items()))}
- valid action steps: {100 * stats["valid_step_fraction"]:.1f}%; rows with no valid step (stop at the end): {stats["fully_padded"]}
{extra_txt}
{_evidence_section(stats)}
## Labels by template

{_table(t_rows, ("template", "family", "rows", "share"))}

## Labels by family

{_table(f_rows, ("family", "rows", "share"))}
{"" if not fam_low else chr(10) + "Families under 3%: " + ", ".join(fam_low) + chr(10)}
## Labels by direction

{_table(d_rows, ("direction", "rows", "share"))}

## Template x direction

{_table(td_rows, ("template",) + DIRECTIONS)}

## Templates under 3%

{rare_txt}

## Samples

![sample grid]({grid_name})
"""


# ----------------------------------------------------------------------------- grid
def _font(size: int = 11):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1
        return ImageFont.load_default()


def draw_inset(
    actions: np.ndarray, mask: np.ndarray, visible: list[dict], size: int = 72, span_m: float = 2.4
) -> Image.Image:
    """Top-down inset of a chunk in the local frame: robot at the bottom centre, x up, y left."""
    img = Image.new("RGBA", (size, size), (255, 255, 255, 215))
    d = ImageDraw.Draw(img)
    s = (size - 8) / span_m
    ox, oy = size / 2, size - 6

    def px(x, y):
        return ox - y * s, oy - x * s

    for v in visible:
        dist, b = float(v["distance"]) + 0.2, float(v["bearing"])
        if dist <= span_m:
            cx, cy = px(dist * np.cos(b), dist * np.sin(b))
            col = CATEGORY_COLORS.get(v["category"], (90, 90, 90))
            d.ellipse([cx - 3, cy - 3, cx + 3, cy + 3], fill=col + (255,))
    pts = [px(0.0, 0.0)] + [px(float(a[0]), float(a[1])) for a in actions]
    d.line(pts, fill=(30, 30, 30, 255), width=1)
    for (x, y), a, m in zip(pts[1:], actions, mask):
        hx, hy = float(a[2]), float(a[3])
        tip = (x - hy * 5, y - hx * 5)
        d.line([(x, y), tip], fill=(200, 30, 30, 255), width=1)
        box = [x - 2, y - 2, x + 2, y + 2]
        d.ellipse(box, fill=(200, 30, 30, 255) if m else None, outline=(200, 30, 30, 255))
    d.polygon([(ox, oy - 5), (ox - 3, oy + 2), (ox + 3, oy + 2)], fill=(20, 90, 200, 255))
    d.rectangle([0, 0, size - 1, size - 1], outline=(80, 80, 80, 255))
    return img


def sample_grid(table, n: int = 12, cols: int = 4, seed: int = 0, thumb: int = 192) -> Image.Image:
    """A grid of ``n`` samples spread over the templates (one per template first, then at random)."""
    if len(table) == 0:
        return Image.new("RGB", (thumb * cols, 40), (255, 255, 255))
    templates = table["template"]
    rng = np.random.default_rng(seed)
    chosen: list[int] = []
    for t in TEMPLATES:
        idx = [i for i, x in enumerate(templates) if x == t]
        if idx and len(chosen) < n:
            chosen.append(int(rng.choice(idx)))
    rest = [i for i in range(len(table)) if i not in set(chosen)]
    if rest and len(chosen) < n:
        chosen += rng.choice(rest, size=min(n - len(chosen), len(rest)), replace=False).tolist()
    n = len(chosen)
    rows = (n + cols - 1) // cols
    cap = 46
    grid = Image.new("RGB", (cols * thumb, rows * (thumb + cap)), (255, 255, 255))
    draw = ImageDraw.Draw(grid)
    font = _font(11)
    sub = table.select(chosen)

    def fit(text: str) -> str:
        while text and draw.textlength(text, font=font) > thumb - 6:
            text = text[:-2] + "…"
        return text

    for k in range(n):
        r = sub[k]
        img = r["image"].convert("RGB").resize((thumb, thumb))
        inset = draw_inset(np.asarray(r["actions"]), np.asarray(r["mask"]), r["visible_objects"])
        img.paste(inset, (thumb - inset.width - 3, thumb - inset.height - 3), inset)
        x0, y0 = (k % cols) * thumb, (k // cols) * (thumb + cap)
        grid.paste(img, (x0, y0))
        draw.text((x0 + 3, y0 + thumb + 2), fit(r["instruction"]), fill=(0, 0, 0), font=font)
        draw.text((x0 + 3, y0 + thumb + 16), fit(f"task: {r['task']}"), fill=(90, 90, 90), font=font)
        draw.text(
            (x0 + 3, y0 + thumb + 30),
            fit(f"{r['template']} · {r['direction']} · {r['sample_kind']}"),
            fill=(90, 90, 90),
            font=font,
        )
    return grid


def save_grid(table, path: Path, n: int = 12, seed: int = 0) -> Path:
    with atomic_path(path) as tmp:
        sample_grid(table, n=n, seed=seed).save(tmp, format="PNG")
    return Path(path)


def write_card(root: Path, table, identity: dict, extra: dict | None = None) -> dict:
    """Writes ``README.md`` and ``samples.png`` into the dataset folder; returns the stats."""
    stats = label_stats(table)
    save_grid(table, Path(root) / "samples.png", seed=int(identity.get("seed", 0)))
    summary = None
    if extra:
        summary = {
            "episode generation rejections": extra.get("episode_generation", {}).get("reasons", {}),
            "episodes skipped": extra.get("skipped_episodes", {}),
            "labelled candidates before template capping": extra.get("candidates"),
        }
    atomic_write_text(Path(root) / "README.md", card_markdown(stats, identity, summary))
    return stats
