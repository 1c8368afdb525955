# One command sets up and runs each job: `make demo`, `make test`.
#   TORCH_SPEC   the torch requirement installed first (default: the 2.13.0 CPU build)
#   SKIP_TORCH=1 skip that step (bring your own torch, e.g. a CUDA build: create the venv
#                with VENV_ARGS=--system-site-packages, or let pip resolve torch)
PYTHON ?= python3
VENV ?= .venv
VENV_ARGS ?=
TORCH_SPEC ?= torch==2.13.0
SKIP_TORCH ?= 0
BIN := $(VENV)/bin
export SDL_VIDEODRIVER ?= offscreen
export WANDB_SILENT ?= true

.PHONY: setup lint test demo bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV_ARGS) $(VENV)
	$(BIN)/pip install -q --upgrade pip
	@if [ "$(SKIP_TORCH)" != "1" ]; then $(BIN)/pip install -q "$(TORCH_SPEC)"; fi
	$(BIN)/pip install -q -e ".[dev]"
	touch $@

setup: $(VENV)/.installed

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test: lint
	$(BIN)/pytest

# Main job on a small embedded default: cases 1 and 5 from the shipped full-preset models
# (trainers/config/demo.yaml; prints Tables 1-3, writes runs/experiment/demo/).
demo: setup
	$(BIN)/python trainers/experiment.py --config-name demo

bench: setup
	$(BIN)/python benchmarks/env_speed.py

clean:
	rm -rf $(VENV) runs outputs .pytest_cache .ruff_cache
