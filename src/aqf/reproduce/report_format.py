"""The study report's building blocks: its section titles, number formatting, the Markdown
document under construction and the self-contained HTML rendering (:mod:`aqf.reproduce.report`
assembles the sections)."""

from __future__ import annotations

import base64
import html
import json
import os
import re
from pathlib import Path

SECTIONS = (
    "Headline: ours against the paper",
    "Setup",
    "Backbone pretraining",
    "Policy training",
    "Closed-loop evaluation",
    "Fixed-instruction probes",
    "Mechanistic analysis",
    "Action-pressure sweep",
)
MODEL_KEYS = {"direct_fusion-full_update": "direct_fusion", "action_qformer-full_update": "action_qformer"}


def json_or_none(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def format_seconds(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600} h {s % 3600 // 60:02d} min" if s >= 3600 else f"{s // 60} min {s % 60:02d} s"


def format_value(x: dict | None, percent: bool) -> str:
    if x is None:
        return "–"
    if percent:
        s = x.get("seed") or x  # the across-seed interval where there are two seeds or more
        base = f"{100 * x['value']:.1f}%"
        if s.get("lo") is None or s["lo"] != s["lo"]:
            return base
        tag = " (seeds)" if s is not x else ""
        return f"{base} [{100 * s['lo']:.1f}, {100 * s['hi']:.1f}]{tag}"
    base = f"{x['value']:.3f}"
    return base if x.get("lo") != x.get("lo") or x.get("lo") is None else f"{base} [{x['lo']:.3f}, {x['hi']:.3f}]"


def format_paper(v: float, percent: bool) -> str:
    return f"{100 * v:.1f}%" if percent else f"{v:.3f}"


class MarkdownDoc:
    """Markdown under construction, with the figures it references (relative to the study root)."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.lines: list[str] = []

    def add(self, *lines: str) -> None:
        self.lines.extend(lines)

    def figure(self, path: Path | None, caption: str) -> None:
        if path is not None and Path(path).is_file():
            rel = os.path.relpath(path, self.root)
            self.add(f"![{caption}]({rel})", "", f"*{caption}*", "")

    def text(self) -> str:
        return "\n".join(self.lines) + "\n"


_IMG = re.compile(r'<img alt="([^"]*)" src="([^"]+)"\s*/?>')
_CSS = """body{font-family:system-ui,-apple-system,Segoe UI,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;
color:#222;line-height:1.45}table{border-collapse:collapse;margin:0.6em 0;font-size:0.85em}th,td{border:1px solid #ccc;
padding:3px 7px;text-align:left}th{background:#f2f2f2}img{max-width:100%;border:1px solid #ddd}code{background:#f5f5f5;
padding:0 3px}pre{background:#f5f5f5;padding:0.6em;overflow-x:auto;font-size:0.8em}h2{border-bottom:1px solid #ddd}"""


def render_html(md_text: str, root: Path, title: str) -> str:
    """Python-Markdown rendering of the report with every local image embedded (self-contained)."""
    import markdown

    body = markdown.markdown(md_text, extensions=["tables", "fenced_code", "md_in_html"])

    def embed(m: re.Match) -> str:
        alt, src = m.group(1), m.group(2)
        p = root / src
        if not p.is_file():
            return f"<em>(missing figure {html.escape(src)})</em>"
        mime = {".png": "image/png", ".gif": "image/gif", ".jpg": "image/jpeg"}.get(p.suffix.lower(), "image/png")
        data = base64.b64encode(p.read_bytes()).decode("ascii")
        return f'<img alt="{alt}" src="data:{mime};base64,{data}">'

    body = _IMG.sub(embed, body)
    return (
        f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
        f"<style>{_CSS}</style></head><body>\n{body}\n</body></html>\n"
    )
