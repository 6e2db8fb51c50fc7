# contiq: the two commands a new machine needs are `make demo` and `make test`.
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

.PHONY: all install test lint typecheck pytest demo docs-check readme-check clean

all: test

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# Reinstall whenever the project metadata changes.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: install
	$(BIN)/mypy kinematics qp trajectories drivers service bench examples

pytest: install
	$(BIN)/python -m pytest

test: lint typecheck pytest

demo: install
	$(BIN)/contiq demo

# Rerun what docs/results.md cites and fail when a documented figure drifted (~2 min; not
# part of `make test`).
docs-check: install
	$(BIN)/python bench/docs_check.py

# Walk README.md top to bottom on the simulator (quick copies of the long experiments).
readme-check: install
	$(BIN)/python bench/readme_check.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
