# Set-up and entry points. `make demo` and `make test` are the two commands of the README.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.stamp-install
# Debian packages for offscreen MuJoCo rendering: EGL (Mesa) first, OSMesa as the fallback.
GL_DEBS := libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 libosmesa6
DEMO_OUT ?= runs/demo
# independent stages side by side (2 processes x 1 torch thread on a 2-core CPU: docs/measured.md)
DEMO_JOBS ?= 2

.PHONY: setup system-deps demo test test-slow test-openpi test-lerobot lint format bench docs clean

setup: system-deps $(STAMP)

# Installs only what is missing, and only as root (otherwise prints what to install).
system-deps:
	@missing=""; for p in $(GL_DEBS); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null; then \
	    echo "installing rendering libraries:$$missing"; \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing) >/dev/null \
	      || { echo "error: could not install$$missing (needed for offscreen rendering)"; exit 1; }; \
	  else \
	    echo "warning: missing Debian packages for offscreen rendering:$$missing (install them as root)"; \
	  fi; \
	fi

$(STAMP): pyproject.toml constraints.txt
	@command -v $(PYTHON) >/dev/null || { echo "error: $(PYTHON) not found (Python 3.11 is required)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade "pip>=24" setuptools wheel
	$(PIP) install -q --no-compile -c constraints.txt -e ".[dev]"
	@# byte-compiled on every core instead of by pip, one file at a time (41 + 44 s instead of 108 s,
	@# 2026-12-24); like pip, it skips the few files that do not parse (exit status 1 for them)
	@$(PY) -m compileall -q -j 0 "$$($(PY) -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')" >/dev/null || true
	@touch $(STAMP)

# The main job: the whole study at the tiny preset (resumable: rerunning continues an interrupted run).
demo: setup
	$(VENV)/bin/aqf reproduce --preset tiny --out $(DEMO_OUT) --jobs $(DEMO_JOBS)

test: setup
	$(VENV)/bin/python -m pytest -n 2 -q

test-slow: setup
	$(VENV)/bin/python -m pytest -n 2 -q -m slow

# The real openpi-client (0.1.2, from the registry, pins numpy<2) against aqf serve, in a throwaway venv.
test-openpi: setup
	$(VENV)/bin/python -m pytest -q -m slow tests/test_serve_openpi.py

# LeRobot 0.4.4 (from the registry, pins torch < 2.11) loads an export, in a throwaway venv.
test-lerobot: setup
	$(VENV)/bin/python -m pytest -q -m slow tests/test_lerobot_export.py

# ruff: lint (pyflakes, pycodestyle, import order) and the formatter's check; `make format` rewrites.
lint: setup
	$(VENV)/bin/ruff check src tests
	$(VENV)/bin/ruff format --check src tests

format: setup
	$(VENV)/bin/ruff check --fix src tests
	$(VENV)/bin/ruff format src tests

# The documentation site (guides + API reference from the docstrings), offline, warnings are errors.
docs: setup
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --site-dir site

bench: setup
	$(VENV)/bin/aqf bench all --json

clean:
	rm -rf $(VENV) runs .pytest_cache site
