# The two commands of the README:  `make bench` (set up + main job)  and  `make test` (set up + tests).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: setup vulkan bench test lint timing

setup: vulkan $(STAMP)

# torch is pinned here, not in pyproject: 2.13.0 installs from a local CPU wheel on this
# project's machines, while an unpinned torch pulls a multi-GB CUDA build.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e ".[dev]"
	touch $@

vulkan:
	@bash scripts/install_vulkan.sh

bench: setup
	$(BIN)/fasa bench

test: setup lint
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check src tests

timing: setup
	$(BIN)/fasa timing --threads 1
