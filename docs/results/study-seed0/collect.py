"""Copies a finished study's report and its small results into this folder (no weights, no data).

    python docs/results/study-seed0/collect.py /work/runs/study57 docs/results/study-seed0

Copied, with their paths relative to the study root so that report.md's figure links resolve:
report.md, every local file it links (its PNGs, the data splits' cards), report/policies.json,
claims.json (every claim with its intervals, verdict and baselines), stages.json and study.json
(the resolved config and the stage times), each seed's comparison tables, analysis.json
(without its per-token curves, which are megabytes) and the sweep's sweep.json / sweep.md with its
plots. PNGs over 150 KB (rollout frames, overlays) are stored with a
256-colour palette to keep the folder at a few MB. Refuses an unfinished study (no report.md).
"""

from __future__ import annotations

import json
import re
import shutil
import sys
from pathlib import Path

LINK = re.compile(r"\]\(([^)\s#]+)\)")  # figures and local pages (the data cards) alike


def _copy(src_root: Path, dst_root: Path, rel: str) -> int:
    src, dst = src_root / rel, dst_root / rel
    if not src.is_file():
        return 0
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)
    return src.stat().st_size


def _shrink_pngs(root: Path, limit: int = 150_000) -> None:
    from PIL import Image

    for p in root.rglob("*.png"):
        if p.stat().st_size > limit:
            Image.open(p).convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(p, optimize=True)


def _compact_json(src: Path, dst: Path) -> int:
    """A JSON file without indentation (the comparison's per-episode counts are long lists)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_text(json.dumps(json.loads(src.read_text()), separators=(",", ":")))
    return dst.stat().st_size


def _analysis_without_curves(src: Path, dst: Path) -> int:
    a = json.loads(src.read_text())
    for r in a.get("rewriting", {}).values():
        r.pop("curves", None)
    for r in a.get("attention", {}).values():
        r.pop("per_row", None)
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_text(json.dumps(a, indent=1))
    return dst.stat().st_size


def collect(study: Path, out: Path) -> int:
    md = study / "report.md"
    if not md.is_file():
        raise SystemExit(f"{study} has no report.md: the study has not finished")
    out.mkdir(parents=True, exist_ok=True)
    total = _copy(study, out, "report.md")
    for rel in LINK.findall(md.read_text()):
        if not rel.startswith(("http://", "https://")):
            total += _copy(study, out, rel)
            if rel.endswith(".md") and (study / rel).is_file():  # a card's own figures, one level down
                for sub in LINK.findall((study / rel).read_text()):
                    if not sub.startswith(("http://", "https://")):
                        total += _copy(study, out, str(Path(rel).parent / sub))
    for rel in ("report/policies.json", "claims.json", "stages.json", "study.json"):
        total += _copy(study, out, rel)
    for seed in sorted(study.glob("seed*")):
        s = seed.name
        for f in sorted((seed / "eval" / "compare").glob("*.json")):  # its .md links figures left out
            total += _compact_json(f, out / f.relative_to(study))
        if (seed / "analysis" / "analysis.json").is_file():
            total += _analysis_without_curves(
                seed / "analysis" / "analysis.json", out / s / "analysis" / "analysis.json"
            )
        for rel in ("sweep/sweep.json", "sweep/sweep.md"):
            total += _copy(study, out, f"{s}/{rel}")
        for f in sorted((seed / "sweep" / "figures").glob("*.png")):
            total += _copy(study, out, str(f.relative_to(study)))
    _shrink_pngs(out)
    return total


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    n = collect(Path(sys.argv[1]), Path(sys.argv[2]))
    print(f"copied {n / 1e6:.2f} MB into {sys.argv[2]}")
