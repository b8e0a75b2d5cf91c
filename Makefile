# Wednesday: one-command setup, tests and demo.
#
#   make setup   system packages (apt, when root), .venv, pinned Python packages, editable install
#   make test    setup, then the whole test suite (GUI tests run under Xvfb through pytest-xvfb)
#   make run     setup, then the GUI on assets/sample when a display exists, else a headless alignment
#   make lint    ruff + mypy
#   make docs    setup, then the documentation site (mkdocs build --strict) into build/site
#   make bench   run the benchmarks (bench/bench_*.py; BENCH=... BENCH_ARGS=... to choose)
#   make clean   remove caches and outputs (keeps .venv and bench/results); `make distclean` also removes .venv
#   make clean-bench   remove bench/results (the benchmark results and their cached pair results)
#
# Every target is idempotent: a second `make setup` only re-checks the system packages (dpkg -s)
# and finds the stamp file up to date.

SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c
.DEFAULT_GOAL := help

PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
REQUIREMENTS := requirements/base.txt requirements/gui.txt requirements/test.txt requirements/docs.txt
DEPS_STAMP := $(VENV)/.stamp-deps

PYTEST_ARGS ?=
# benchmark scripts to run (all by default) and their arguments, e.g.
#   make bench BENCH=bench/bench_global.py BENCH_ARGS="--only bunny"
BENCH ?= $(sort $(wildcard bench/bench_*.py))
BENCH_ARGS ?=
SAMPLE ?= assets/sample
SAMPLE_OUT ?= out/sample
APT_GET ?= apt-get
PIP_VERSION ?= 26.3

# open3d-cpu needs libusb; the rest is Xvfb and what Qt's xcb platform and VTK's OpenGL load.
APT_PACKAGES := libusb-1.0-0 xvfb xauth libxcb-icccm4 libxcb-keysyms1 libxcb-image0 \
	libxcb-render-util0 libxcb-xinerama0 libxcb-xkb1 libxkbcommon-x11-0 libxcb-cursor0 \
	libgl1 libegl1 libglib2.0-0 libfontconfig1 libdbus-1-3

.PHONY: help setup system test run lint docs bench clean clean-bench distclean

help:
	@sed -n '/^$$/q; 2,$$s/^# \{0,1\}//p' $(firstword $(MAKEFILE_LIST))

setup: system $(DEPS_STAMP)

# System packages: check each one with dpkg; install only the missing ones (root) or say how (not root).
system:
	@missing=""; \
	for p in $(APT_PACKAGES); do \
	  dpkg -s "$$p" >/dev/null 2>&1 || missing="$$missing $$p"; \
	done; \
	if [ -z "$$missing" ]; then \
	  echo "system packages: all present"; \
	elif [ "$$(id -u)" = "0" ]; then \
	  echo "system packages: installing$$missing"; \
	  $(APT_GET) update; \
	  DEBIAN_FRONTEND=noninteractive $(APT_GET) install -y --no-install-recommends $$missing; \
	else \
	  echo "error: missing system packages:$$missing" >&2; \
	  echo "install them with:" >&2; \
	  echo "  sudo apt-get install -y$$missing" >&2; \
	  exit 1; \
	fi

$(PY):
	@command -v $(PYTHON) >/dev/null 2>&1 || { \
	  echo "error: $(PYTHON) not found; Wednesday needs CPython 3.11 (set PYTHON=/path/to/python3.11)" >&2; \
	  exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet pip==$(PIP_VERSION)

$(DEPS_STAMP): $(REQUIREMENTS) pyproject.toml | $(PY)
	$(PIP) install $(addprefix -r ,$(REQUIREMENTS))
	$(PIP) install -e . --no-deps
	@touch $@

test: setup
	$(PY) -m pytest $(PYTEST_ARGS)

run: setup
	@if [ -n "$${DISPLAY:-}$${WAYLAND_DISPLAY:-}" ] && $(PY) -c "import wednesday_gui.app" >/dev/null 2>&1; then \
	  echo "starting the GUI on $(SAMPLE)"; \
	  $(VENV)/bin/wednesday-gui $(SAMPLE); \
	else \
	  if [ -z "$${DISPLAY:-}$${WAYLAND_DISPLAY:-}" ]; then \
	    echo "no display (DISPLAY and WAYLAND_DISPLAY are unset): running the headless alignment instead"; \
	  else \
	    echo "the GUI (wednesday_gui.app) is not importable: running the headless alignment instead"; \
	  fi; \
	  $(VENV)/bin/wednesday align $(SAMPLE) --out $(SAMPLE_OUT); \
	  echo "results: $(SAMPLE_OUT)/ (poses.json, poses.csv, graph.json, config.yaml, summary.json, report.html, report.pdf, stages/, wednesday.log)"; \
	fi

lint: setup
	$(VENV)/bin/ruff check engine wednesday_gui tests bench assets docs
	$(VENV)/bin/mypy

# mkdocs.yml, docs/; docs/hooks.py generates the CLI, settings and API references from the code
docs: setup
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --site-dir build/site

bench: setup
	$(PIP) install -r requirements/bench.txt
	@if [ -z "$(strip $(BENCH))" ]; then echo "no benchmark scripts yet (bench/bench_*.py)"; fi
	@for b in $(BENCH); do echo "== $$b $(BENCH_ARGS)"; $(PY) "$$b" $(BENCH_ARGS); done

# bench/results is kept: it holds the benchmark results the documentation quotes and the cached pair results
# that later benchmark runs reuse (slow to compute again). `make clean-bench` removes it.
clean:
	rm -rf out build dist .pytest_cache .ruff_cache .mypy_cache .wednesday-cache
	find . -path ./$(VENV) -prune -o -name __pycache__ -type d -prune -exec rm -rf {} +
	find . -path ./$(VENV) -prune -o -name '*.egg-info' -type d -prune -exec rm -rf {} +

clean-bench:
	rm -rf bench/results

distclean: clean
	rm -rf $(VENV)
