"""The built wheel, installed outside the repository, finds its shipped presets and runs.

The default-tier test installs the wheel with ``--no-deps`` into a fresh venv that borrows this
venv's installed dependencies through a plain path entry (nested ``.pth`` files, such as the
editable install's pointer to ``src/``, are not processed there), so only the wheel's own files
provide ``aqf``. The ``slow`` test installs the wheel with its dependencies as a user would."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _build_wheel(tmp: Path) -> Path:
    """Builds the wheel from a copy of the sources (a build writes into its source tree)."""
    src = tmp / "src-copy"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    shutil.copytree(REPO / "src", src / "src", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    dist = tmp / "dist"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(dist), str(src)],
        check=True,
        capture_output=True,
        text=True,
        timeout=300,
    )
    wheels = sorted(dist.glob("action_qformer-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


def _fresh_venv(tmp: Path, borrow_deps: bool) -> Path:
    env_dir = tmp / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    if borrow_deps:
        site = Path(
            subprocess.run(
                [str(env_dir / "bin" / "python"), "-c", "import sysconfig;print(sysconfig.get_paths()['purelib'])"],
                check=True,
                capture_output=True,
                text=True,
            ).stdout.strip()
        )
        (site / "_borrowed_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return env_dir


def _run(env_dir: Path, args: list[str], cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "AQF_CONFIG_DIR", "VIRTUAL_ENV")}
    env["PATH"] = f"{env_dir / 'bin'}:{env.get('PATH', '')}"
    return subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def _check_installed_aqf(env_dir: Path, work: Path) -> None:
    where = _run(
        env_dir,
        [
            str(env_dir / "bin" / "python"),
            "-c",
            "import aqf, aqf.config as c; print(aqf.__file__); print(c.config_dir())",
        ],
        work,
    )
    assert where.returncode == 0, where.stderr
    module_file, presets = where.stdout.split()
    assert Path(module_file).is_relative_to(env_dir), f"aqf imported from {module_file}, not the wheel"
    assert Path(presets).is_relative_to(env_dir) and Path(presets, "tiny.yaml").is_file()

    listed = _run(env_dir, [str(env_dir / "bin" / "aqf"), "config", "list"], work)
    assert listed.returncode == 0, listed.stderr
    assert {"tiny", "study", "paper"} <= set(listed.stdout.split())

    shown = _run(env_dir, [str(env_dir / "bin" / "aqf"), "config", "show", "--preset", "tiny"], work)
    assert shown.returncode == 0, shown.stderr
    assert "preset: tiny" in shown.stdout

    rendered = _run(
        env_dir,
        [
            str(env_dir / "bin" / "aqf"),
            "sim",
            "render",
            "--preset",
            "tiny",
            "--scene-index",
            "0",
            "--set",
            "sim.camera.width=64",
            "--set",
            "sim.camera.height=64",
            "--out",
            "render",
        ],
        work,
    )
    assert rendered.returncode == 0, rendered.stderr
    assert list((work / "render").glob("*.png")), "sim render wrote no PNG"


def test_wheel_installed_outside_the_repo_runs_with_shipped_presets(tmp_path):
    wheel = _build_wheel(tmp_path)
    env_dir = _fresh_venv(tmp_path, borrow_deps=True)
    inst = _run(
        env_dir, [str(env_dir / "bin" / "pip"), "install", "-q", "--no-deps", "--no-index", str(wheel)], tmp_path
    )
    assert inst.returncode == 0, inst.stderr
    work = tmp_path / "elsewhere"
    work.mkdir()
    _check_installed_aqf(env_dir, work)


@pytest.mark.slow
def test_wheel_with_its_dependencies_in_a_fresh_venv(tmp_path):
    """The quick start from the wheel: ``pip install -c constraints.txt action_qformer-*.whl``."""
    wheel = _build_wheel(tmp_path)
    env_dir = _fresh_venv(tmp_path, borrow_deps=False)
    inst = _run(
        env_dir,
        [str(env_dir / "bin" / "pip"), "install", "-q", "-c", str(REPO / "constraints.txt"), str(wheel)],
        tmp_path,
        timeout=1800,
    )
    assert inst.returncode == 0, inst.stderr[-2000:]
    work = tmp_path / "elsewhere"
    work.mkdir()
    _check_installed_aqf(env_dir, work)
