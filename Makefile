# Each target sets itself up on a fresh machine (see scripts/setup_env.sh).
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.qgait-installed

.PHONY: setup test test-fast demo bench bench-planner bench-tracker bench-render lint clean

$(STAMP): pyproject.toml scripts/setup_env.sh
	VENV=$(VENV) bash scripts/setup_env.sh
	touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest

test-fast: $(STAMP)
	$(PY) -m pytest -m "not slow"

demo: $(STAMP)
	$(PY) -m control.demo --out runs/demo

bench: bench-render bench-planner

bench-render: $(STAMP)
	$(PY) -m synth_data.bench

bench-planner: $(STAMP)
	$(PY) -m control.bench

bench-tracker: $(STAMP)
	$(PY) -m tracking.benchmark make
	$(PY) -m tracking.benchmark run --models models/ --ablation

lint: $(STAMP)
	$(PY) -m ruff check .

clean:
	rm -rf runs .pytest_cache .ruff_cache
