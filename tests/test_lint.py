"""The code passes the project's linter and formatter check (``make lint``; rules in pyproject.toml)."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("command", [["check"], ["format", "--check"]], ids=["lint", "format"])
def test_ruff_is_clean(command):
    done = subprocess.run(
        [sys.executable, "-m", "ruff", *command, "src", "tests"], cwd=ROOT, capture_output=True, text=True
    )
    assert done.returncode == 0, (
        f"`ruff {' '.join(command)}` found problems (`make format` fixes most):\n"
        + done.stdout[-4000:]
        + done.stderr[-2000:]
    )
