# README's two commands, `make run` and `make test`, are all a fresh clone needs: each builds .venv first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install system-packages run test test-fast lint bench clean

install: system-packages $(STAMP)

# System packages outside pip: OSMesa for MuJoCo's offscreen renderer on a CPU machine (`cpig_jax.viz.render`;
# a GPU machine uses EGL, libegl1) and Chromium for the page tests (Brax viewer, report). Installed with
# apt-get when missing and this is root on Debian/Ubuntu; otherwise the command to run is printed, and the
# tests that need them are skipped (under CI=true they fail instead).
SYSTEM_PACKAGES ?= libosmesa6 chromium

system-packages:
	@missing=""; for p in $(SYSTEM_PACKAGES); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -z "$$missing" ]; then exit 0; fi; \
	if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	  echo "installing system packages:$$missing"; \
	  apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q $$missing; \
	else \
	  echo "system packages missing:$$missing"; \
	  echo "  install them with: sudo apt-get install -y$$missing"; \
	  echo "  (libosmesa6: rendering MuJoCo tasks on a CPU; chromium: the browser tests, skipped without it)"; \
	fi

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	$(BIN)/pip install -e ".[dev]"
	touch $(STAMP)

# A short default run that shows a learning curve: CPIG on dense Navigation, 2 seeds side by side, small
# networks, 16 envs x 8 updates per iteration, 40-episode evaluations every 1600 env steps (2 warm-up
# chunks, then 8 learning ones); eval return -23.7 +- 0.6 -> -19.3 +- 0.4 (2026-12-22, 5c69b1c, 2 min 19 s on
# the 2-core machine); on a fresh clone (2026-12-18): 2 min 1 s, after 1 min 28 s of installing (README).
RUN_ARGS ?= --env navigation --steps 16000 --seeds 2 --n-envs 16 --eval-every 1600 --eval-episodes 40 \
	--set warmup_steps=3200 --set updates_per_step=8 --set batch_size=128 --set gamma=0.95 \
	--set actor_lr=1e-3 --set critic_lr=1e-3 --set actor_hidden=64 --set critic_hidden=64,64 \
	--set code_dim=16 --set encoder_hidden=32 --set decoder_hidden=64 --set eval_candidates=10

run: $(STAMP)
	JAX_PLATFORMS=$${JAX_PLATFORMS:-cpu} $(BIN)/python -m cpig_jax.run $(RUN_ARGS)

# Two pytest-xdist workers (the CI machine has 2 cores; XLA compiles on one thread); tests/conftest.py keeps
# each test module on one worker, hands out the heavy ones first and shares one compilation cache.
# TEST_WORKERS=0 runs everything in this process.
TEST_WORKERS ?= 2
PYTEST := JAX_PLATFORMS=cpu $(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadgroup --no-loadscope-reorder

test: install
	$(PYTEST) tests

test-fast: $(STAMP)
	$(PYTEST) -m "not slow" tests

lint: $(STAMP)
	$(BIN)/ruff check cpig_jax envs experiments tests

bench: $(STAMP)
	JAX_PLATFORMS=$${JAX_PLATFORMS:-cpu} $(BIN)/python experiments/bench.py envs
	JAX_PLATFORMS=$${JAX_PLATFORMS:-cpu} $(BIN)/python experiments/bench.py train

clean:
	rm -rf $(VENV) runs .pytest_cache
