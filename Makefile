# The two commands: `make demo` and `make test`. Both create .venv when it is missing.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test lint fmt schemas bench samples clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,plots]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/rt-estimator demo

test: $(STAMP) lint
	$(BIN)/python -m tests.warm_kernels  # once, before two workers race to compile them
	$(BIN)/python -m pytest -q -n 2 --dist worksteal

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check rt_estimator tests bench examples

fmt: $(STAMP)
	$(BIN)/ruff format rt_estimator tests bench examples
	$(BIN)/ruff check --fix .

schemas: $(STAMP)
	$(BIN)/rt-estimator schemas

samples: $(STAMP)  # remake recordings/ (sample, shipped models) and bench/results/eval.*
	$(BIN)/python recordings/make_samples.py --paper

bench: $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[dev,plots,bench]'
	$(BIN)/rt-estimator bench all

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
	find . -name __pycache__ -prune -exec rm -rf {} +
