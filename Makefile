# omp-bench: `make demo` sets up and runs a small real benchmark job; `make test` runs the tests.
PYTHON ?= python3
VENV ?= .venv
# CPU build by default; CUDA users: make install TORCH_SPEC="torch==2.13.0 --index-url <their CUDA wheel index>"
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
export MUJOCO_GL ?= egl

.PHONY: install sysdeps demo test test-fast bench clean

install: $(VENV)/.installed

# Headless MuJoCo rendering needs EGL and Mesa's drivers (software rendering without a GPU).
sysdeps:
	@if command -v dpkg >/dev/null && ! dpkg -s libegl1 libgl1-mesa-dri >/dev/null 2>&1; then \
	  echo "installing EGL / Mesa for headless MuJoCo rendering"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
	  $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq libegl1 libgl1-mesa-dri >/dev/null; \
	fi

$(VENV)/.installed: pyproject.toml
	$(MAKE) sysdeps
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q $(TORCH_SPEC)
	$(BIN)/pip install -q -e ".[dev]"
	touch $@

demo: install
	$(BIN)/omp-bench train --method omp-dde --task metaworld-drawer-close --profile smoke \
	  --out results/runs/demo/omp-dde/metaworld-drawer-close/seed0

test: install
	$(BIN)/python -m pytest -q

test-fast: install
	$(BIN)/python -m pytest -q -m "not slow"

clean:
	rm -rf results/runs results/tables results/bench
