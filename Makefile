# Two entry points for a fresh clone: `make train` (the main job) and `make test`.
#
# Everything is installed from the committed lock (uv.lock, with hashes) into .venv:
# pip bootstraps exactly one pinned tool, uv (requirements/uv.txt, hash-checked), into .tools,
# and `uv sync --locked` installs the locked versions and builds the Rust extension. A lock that
# is out of date with pyproject.toml is an error, never a silent re-resolve.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
TOOLS := .tools
UV := $(TOOLS)/bin/uv
# Use this machine's Python; never download one.
export UV_PYTHON_DOWNLOADS := never
export UV_PROJECT_ENVIRONMENT := $(abspath $(VENV))
# mkdocs-material's end-of-life banner is not about this project's docs.
export NO_MKDOCS_2_WARNING := 1
# The extras `make train` and `make test` need, by name: smax-record (jaxmarl, for tools/record_smax.py)
# is left out, and conflicts with them (pyproject.toml), so --all-extras would not resolve.
EXTRAS := --extra test --extra train --extra sweep --extra pettingzoo --extra tensorboard --extra torchrl --extra benchmarl
SYNC := $(UV) sync --locked $(EXTRAS) --python $(PY)

.PHONY: develop test docs test-fast mutants demo train bench bench-smax wheel lock-upgrade clean nightly miri fuzz record-smax

$(UV): requirements/uv.txt
	$(PY) -m venv $(TOOLS)
	$(TOOLS)/bin/pip install -q --disable-pip-version-check --require-hashes -r requirements/uv.txt
	touch $(UV)

# The locked dependencies, the dev tools and the package itself (the extension built with the
# fast `release` profile; uv rebuilds it when rust/ changes).
develop: $(UV)
	$(SYNC)

# The TorchRL / BenchMARL integration tests (tests/test_*torchrl*.py, tests/test_benchmarl.py) need the
# extras torchrl and benchmarl in SYNC's install; without them those tests skip.
# cargo fmt --check: rustfmt ships in rustup's default profile, and unformatted Rust had crept in.
# The docs build without --quiet: with mkdocs 1.6 --quiet drops the warnings, so --strict never
# saw a broken link (tests/test_docs_build.py builds a copy with one and expects the failure).
test: develop
	cargo fmt --check
	cargo test -q -p res_core_kernels
	$(BIN)/python -m pytest -q
	$(BIN)/mkdocs build --strict --site-dir site

# The documentation site (docs/, mkdocs.yml) into site/; --strict: a broken link or reference fails.
docs: develop
	$(BIN)/mkdocs build --strict --site-dir site

# The developers' quick loop (about 2 minutes): the tests not marked slow.
test-fast: develop
	$(BIN)/python -m pytest -q -m "not slow"

# The SMAX reference data the tests replay (tests/data/smax: jax.random's draws and jaxmarl's
# episodes of every map), recorded with jaxmarl 0.2.0 and jax 0.10.2 in their own environment
# (.venv-smax-record, the smax-record extra); not part of make test, which needs neither.
RECORD_VENV := .venv-smax-record
record-smax: $(UV)
	UV_PROJECT_ENVIRONMENT=$(abspath $(RECORD_VENV)) $(UV) sync --locked --no-install-project --extra smax-record --python $(PY)
	$(RECORD_VENV)/bin/python tools/record_smax.py --out tests/data/smax

# SMAX's raw speed against jaxmarl's jitted, vmapped SMAX (bench/env_speed.py --suite smax), both in one
# process: a venv of its own (.venv-smax-bench) from the lock with the smax-record extra (jaxmarl,
# jax) and the project (its base dependencies resolve with jaxmarl's pins; the extra conflicts with
# train's, so it never enters .venv). The extension is built with the `dist` profile, as for `make bench`
# (BENCH_SMAX_PROFILE=release: the quicker build).
BENCH_SMAX_VENV := .venv-smax-bench
BENCH_SMAX_PROFILE ?= dist
bench-smax: $(UV)
	MATURIN_PEP517_ARGS="--profile $(BENCH_SMAX_PROFILE)" UV_PROJECT_ENVIRONMENT=$(abspath $(BENCH_SMAX_VENV)) \
	  $(UV) sync --locked --no-dev --extra smax-record --python $(PY) --reinstall-package res-core
	$(BENCH_SMAX_VENV)/bin/python bench/env_speed.py --suite smax

# Mutation probes over the learner, the returns and the targets (tools/mutants.py); not part of make test.
mutants: develop
	$(BIN)/python tools/mutants.py

demo: develop
	$(BIN)/python -m res_core.demo

# The paper's predator-prey (native paper suite, MADDPG prey) at a short budget with its own
# explicit schedule; a second `make train` resumes (or just re-reports) the same run.
QUICKSTART := runs/quickstart
train: develop
	if [ -f $(QUICKSTART)/checkpoint.pt ]; then $(BIN)/res-train --resume $(QUICKSTART); else \
	  $(BIN)/res-train --env predator_prey --algo res_qmix --t-max 40000 --epsilon-anneal-time 20000 \
	    --target-update-interval 160 --seed 0 --out $(QUICKSTART); fi

# Benchmarks run on the fully optimized `dist` profile (fat LTO, one codegen unit).
bench: $(UV)
	MATURIN_PEP517_ARGS="--profile dist" $(SYNC) --reinstall-package res-core
	$(BIN)/python bench/ops.py
	$(BIN)/python bench/update.py
	$(SYNC) --reinstall-package res-core

# Move every locked version to the newest that pyproject.toml allows; then run `make test`.
lock-upgrade: $(UV)
	$(UV) lock --upgrade --python $(PY)

# A wheel that installs without Rust: abi3 (one file for CPython >= 3.10, the requires-python
# floor) and manylinux2014 (glibc >= 2.17, linked by zig from the `ziglang` dev dependency), built
# with the fat-LTO `dist` profile into target/wheels. Build once, then `pip install` it anywhere.
# maturin finds zig as `python -m ziglang` through the python on PATH, hence .venv/bin first.
wheel: develop
	PATH="$(abspath $(BIN)):$$PATH" $(BIN)/maturin build --profile dist --zig --compatibility manylinux2014 --out target/wheels

# Checks of the native code beyond `make test`, on nightly Rust (docs/contributing-native.md);
# neither is in CI's path. `make miri` runs the kernels' tests under Miri (undefined behaviour,
# leaks); `make fuzz` runs every libFuzzer target of rust/kernels/fuzz for FUZZ_SECONDS each, one
# after the other, and fails if any of them crashed (the input lands in fuzz/artifacts/TARGET).
FUZZ_SECONDS ?= 600
CARGO_FUZZ_VERSION := 0.13.2
CARGO_FUZZ := $(TOOLS)/cargo/bin/cargo-fuzz

nightly:
	rustup toolchain list | grep -q '^nightly' || rustup toolchain install nightly --profile minimal
	rustup component add --toolchain nightly miri rust-src

$(CARGO_FUZZ):
	cargo install --locked cargo-fuzz@$(CARGO_FUZZ_VERSION) --root $(TOOLS)/cargo

# Tree Borrows: rayon's crossbeam-epoch is known to break the (stricter, experimental) Stacked
# Borrows rules, though not Tree Borrows, so under Stacked Borrows Miri stops inside rayon.
# Deterministic floats: Miri otherwise adds a few ulps of noise to exp, log1p and the like (which
# IEEE leaves unspecified), and the tests that pin the kernels bit for bit to libm would fail.
# Ignore leaks: rayon never joins the workers of its global pool nor of a dropped ThreadPool, and
# Miri reports such threads still running at exit as an error after every test has passed.
# MIRI_TESTS: a libtest filter (e.g. qmix:: or returns::); empty runs every test.
MIRI_TESTS ?=
miri: nightly
	MIRIFLAGS="-Zmiri-tree-borrows -Zmiri-deterministic-floats -Zmiri-ignore-leaks $(MIRIFLAGS)" \
	  cargo +nightly miri test -p res_core_kernels --lib -- $(MIRI_TESTS)

fuzz: nightly $(CARGO_FUZZ)
	cd rust/kernels && export PATH="$(abspath $(TOOLS)/cargo/bin):$$PATH" && failed= && \
	for target in $$(cargo +nightly fuzz list); do \
	  echo "== fuzz $$target for $(FUZZ_SECONDS) s"; \
	  cargo +nightly fuzz run $$target -- -max_total_time=$(FUZZ_SECONDS) -timeout=30 -print_final_stats=1 \
	    || failed="$$failed $$target"; \
	done; \
	if [ -n "$$failed" ]; then echo "fuzz: crashes in:$$failed (inputs in rust/kernels/fuzz/artifacts)"; exit 1; fi

clean:
	rm -rf $(VENV) $(TOOLS) $(RECORD_VENV) $(BENCH_SMAX_VENV) target
