# Two entry points for a fresh clone: `make train` (the main job) and `make test`.
# Everything is installed into .venv; pip's cache makes repeated setups fast.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
export VIRTUAL_ENV := $(abspath $(VENV))

.PHONY: develop test demo train bench clean

$(BIN)/maturin:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q "maturin>=1.7,<2"

# Builds the Rust extension (release) and installs the package with its extras into .venv.
develop: $(BIN)/maturin
	$(BIN)/maturin develop --release --extras test,train,sweep

test: develop
	cargo test -q -p res_core_kernels
	$(BIN)/python -m pytest -q

demo: develop
	$(BIN)/python -m res_core.demo

train: develop
	$(BIN)/res-train --env predator_prey --algo res_qmix --t-max 40000 --seed 0 --out runs/quickstart

bench: develop
	$(BIN)/python bench/ops.py
	$(BIN)/python bench/update.py

clean:
	rm -rf $(VENV) target
