# Two entry points for a fresh machine: `make demo` and `make test`.
# Both create .venv if missing and install everything the project needs, at the versions of
# constraints.txt (those the README's figures were measured with).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test test-fast benchmark soak docs clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

# torch first, pinned to the local CPU build, and only when it is missing:
# an unpinned `torch` from a dependency resolver would pull a multi-GB CUDA build.
# Editable, so that gluestick_loc/configs/*.yaml stay editable in the checkout. The install also
# compiles the RANSAC loop (setup.py); a change to its source reinstalls.
$(STAMP): pyproject.toml setup.py constraints.txt gluestick_loc/localization/_ransac_core.cpp | $(BIN)/python
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[test,dask]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m pipelines.demo

test: $(STAMP)
	$(BIN)/python -m pytest tests

# The inner loop (about a minute on 2 cores): every test file, without the tests tests/slow.txt
# lists (end-to-end runs, kills, renders). CI runs the full `make test`.
test-fast: $(STAMP)
	$(BIN)/python -m pytest tests -m "not slow" -q

benchmark: $(STAMP)
	$(BIN)/python -m gluestick_loc.benchmarks.speed

# Crash-safety soak (minutes): 50 kills at chosen file operations, each rerun compared bit for bit.
soak: $(STAMP)
	$(BIN)/python -m tests.soak

# The tables of README.md and docs/ again from their committed JSON (docs/data/); a test checks them.
docs: $(STAMP)
	$(BIN)/python -m gluestick_loc.evaluation.docs_tables README.md docs/*.md docs/experiments/*.md

clean:
	rm -rf outputs .pytest_cache
