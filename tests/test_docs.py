"""The documentation: the site builds offline with warnings as errors, its API reference comes from
the docstrings, and the README stays short with working links."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MKDOCS = shutil.which("mkdocs", path=str(Path(sys.executable).parent))


@pytest.mark.skipif(MKDOCS is None, reason="mkdocs is not installed (pip install -e '.[dev]')")
def test_site_builds_strictly_with_the_api_reference(tmp_path):
    site = tmp_path / "site"
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    run = subprocess.run(
        [MKDOCS, "build", "--strict", "--site-dir", str(site), "--config-file", str(REPO / "mkdocs.yml")],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert not re.search(r"^WARNING", run.stderr, flags=re.M), run.stderr[-3000:]
    serve_api = (site / "api" / "serve" / "index.html").read_text()
    assert "parse_observation" in serve_api and "PolicyServer" in serve_api  # from the docstrings
    assert "log_summary" in (site / "api" / "tracking" / "index.html").read_text()
    for page in ("guide/serving", "guide/tracking", "getting-started", "measured", "tests"):
        assert (site / page / "index.html").is_file(), page
    assert "openpi" in (site / "guide" / "serving" / "index.html").read_text()


def test_readme_is_short_starts_with_the_two_commands_and_its_links_resolve():
    text = (REPO / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    first_block = text.split("```bash\n", 1)[1].split("```", 1)[0].splitlines()
    assert [line.split()[:2] for line in first_block] == [["make", "demo"], ["make", "test"]]
    links = re.findall(r"\]\(([^)#\s]+)", text)
    local = [lnk for lnk in links if not lnk.startswith(("http://", "https://"))]
    assert local, "the README links to no page"
    missing = [lnk for lnk in local if not (REPO / lnk).exists()]
    assert not missing, missing
