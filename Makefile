# README's two commands, `make run` and `make test`, are all a fresh clone needs: each builds .venv first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install run test test-fast lint bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	$(BIN)/pip install -e ".[dev]"
	touch $(STAMP)

run: $(STAMP)
	JAX_PLATFORMS=$${JAX_PLATFORMS:-cpu} $(BIN)/python -m cpig_jax.run --env navigation --steps 20000 --seeds 2

test: $(STAMP)
	JAX_PLATFORMS=cpu $(BIN)/python -m pytest -q tests

test-fast: $(STAMP)
	JAX_PLATFORMS=cpu $(BIN)/python -m pytest -q -m "not slow" tests

lint: $(STAMP)
	$(BIN)/ruff check cpig_jax envs experiments tests

bench: $(STAMP)
	JAX_PLATFORMS=$${JAX_PLATFORMS:-cpu} $(BIN)/python experiments/bench_envs.py
	JAX_PLATFORMS=$${JAX_PLATFORMS:-cpu} $(BIN)/python experiments/bench_train.py

clean:
	rm -rf $(VENV) runs .pytest_cache
