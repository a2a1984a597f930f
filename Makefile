# One entry point for users and CI. A new machine needs only python3.11, pip, gcc.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: setup run test lint format bench screenshots default-design clean

setup: $(STAMP)

$(STAMP): shared/pyproject.toml backend/pyproject.toml frontend/pyproject.toml requirements-dev.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e shared -e backend -e frontend -r requirements-dev.txt
	touch $(STAMP)

# The main job: the dashboard on the simulated AFM (service + browser UI); prints the URL to open.
run: setup
	$(BIN)/afm dashboard

# The whole test suite: lint, format check, tests (doctests of the packages included).
test: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/pytest -n 2 --dist loadgroup --durations=25 tests backend/afm shared/afm_shared frontend/afm_ui

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: setup
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

bench: setup
	$(BIN)/python bench/run.py

# The operator's screen in its main situations, regenerated into docs/ui/ (real backend, UI and Chromium).
screenshots: setup
	$(BIN)/python -m tests.e2e.screenshots

# Regenerate the design the product ships as its default (tests check it matches).
default-design: setup
	$(BIN)/afm design --preset paper --out backend/afm/data/designs/paper.json --quiet

clean:
	rm -rf $(VENV) out .pytest_cache .ruff_cache
