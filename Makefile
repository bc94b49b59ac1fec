# pedpnp: `make train` and `make test` do all the set-up on a fresh clone.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# CPU torch by default; a GPU user installs their torch into .venv first, then `make install CONSTRAINTS=`.
CONSTRAINTS ?= constraints/cpu.txt
PIP_C := $(if $(CONSTRAINTS),-c $(CONSTRAINTS),)
STAMP := $(VENV)/.installed
ARGS ?=

.PHONY: install train test test-slow lint format clean bench repro mlflow-ui

$(STAMP): pyproject.toml $(CONSTRAINTS)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check $(PIP_C) -e '.[dev,pipeline,sweep]'
	touch $(STAMP)

install: $(STAMP)

train: $(STAMP)
	$(BIN)/python -m pedpnp.train $(ARGS)

repro: $(STAMP)  # the paper-tables pipeline (dvc.yaml, params.yaml); stages find python in .venv
	PATH=$(CURDIR)/$(BIN):$$PATH $(BIN)/dvc repro $(ARGS)

mlflow-ui: $(STAMP)
	$(BIN)/mlflow ui --backend-store-uri sqlite:///$(CURDIR)/mlflow.db $(ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest -q $(ARGS)

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff format --check src tests benchmarks
	$(BIN)/ruff check src tests benchmarks

format: $(STAMP)
	$(BIN)/ruff format src tests benchmarks
	$(BIN)/ruff check --fix src tests benchmarks

bench: $(STAMP)  # each writes JSON with machine info into benchmarks/results/
	$(BIN)/python benchmarks/simulate.py --scale cpu
	$(BIN)/python benchmarks/metrics.py
	$(BIN)/python benchmarks/forward_backward.py --scale cpu --models fcn sagnn --actors 10 30
	$(BIN)/python benchmarks/train_step.py --scale cpu --loader
	$(BIN)/python benchmarks/train_step.py --scale cpu --models fcn sagnn --bf16 --tag bf16
	$(BIN)/python benchmarks/train_step.py --scale cpu --models sagnn --concat-f-actor --eval-batches 0 --tag split
	$(BIN)/python benchmarks/cost_model.py --scale cpu --actors 30 --warmup 1
	$(BIN)/python benchmarks/scaling.py --scale cpu
	$(BIN)/python benchmarks/collect.py

clean:
	rm -rf $(VENV) .cache outputs multirun mlflow.db mlartifacts .pytest_cache .ruff_cache
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
