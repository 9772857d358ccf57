# Two entry points for a fresh clone: `make train` (the main job) and `make test`.
# Everything is installed into .venv; pip's cache makes repeated setups fast.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
export VIRTUAL_ENV := $(abspath $(VENV))

.PHONY: develop test demo train bench wheel clean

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

# A wheel that installs without Rust: abi3 (one file for CPython >= 3.10, the requires-python
# floor) and manylinux2014 (glibc >= 2.17, linked by zig from the `ziglang` dev dependency), built
# with the fat-LTO `dist` profile into target/wheels. Build once, then `pip install` it anywhere.
# maturin finds zig as `python -m ziglang` through the python on PATH, hence .venv/bin first.
wheel: $(BIN)/maturin
	PATH="$(abspath $(BIN)):$$PATH" $(BIN)/maturin build --profile dist --zig --compatibility manylinux2014 --out target/wheels

clean:
	rm -rf $(VENV) target
