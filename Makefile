# Every target bootstraps .venv and a release build of abot_core on first use; later runs reuse
# them and rebuild only what changed.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
SYSTEM := $(VENV)/.system-stamp
DEPS := $(VENV)/.deps-stamp
BUILD := $(VENV)/.build-stamp
RUST_SRC := $(shell find crates -path '*/fuzz' -prune -o \( -name '*.rs' -o -name Cargo.toml \) -print) \
            Cargo.toml Cargo.lock pyproject.toml
export VIRTUAL_ENV := $(abspath $(VENV))
export PATH := $(abspath $(VENV))/bin:$(PATH)
export PYO3_PYTHON := $(abspath $(PY))
# lerobot and huggingface_hub must never go online (nothing here can be downloaded).
export HF_HUB_OFFLINE := 1
# Headless MuJoCo rendering (libegl ships with the system; osmesa would need libosmesa6).
export MUJOCO_GL ?= egl

.PHONY: help demo test test-quick test-rust test-python wheel bench lint fuzz clean

help: ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-12s %s\n", $$1, $$2}'

$(PY):
	python3 -m venv $(VENV)

# FFmpeg's shared libraries (Debian 12), for torchcodec: its wheel ships none, and the loader
# decodes with it when they are there (PyAV, with its own FFmpeg, otherwise).
FFMPEG_LIBS := libavcodec59 libavformat59 libavutil57 libswscale6 libswresample4 libavdevice59 \
               libavfilter8
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

$(SYSTEM): | $(PY)
	dpkg -s $(FFMPEG_LIBS) >/dev/null 2>&1 || { $(SUDO) apt-get update -q && \
	    $(SUDO) apt-get install -y -q --no-install-recommends $(FFMPEG_LIBS); }
	touch $@

# uv installs the same pinned set as pip does, several times faster (parallel downloads).
UV := $(VENV)/bin/uv --quiet pip install --no-cache --python $(PY)
$(DEPS): requirements.txt requirements-libero.txt $(SYSTEM) | $(PY)
	$(PY) -m pip install -q --no-cache-dir uv==0.13.15
	$(UV) -r requirements.txt
	# openpi's own client, for the server's wire test; it pins numpy < 2, which it does not need
	$(UV) --no-deps openpi-client==0.1.2
	$(UV) --no-deps -r requirements-libero.txt
	touch $@

$(BUILD): $(DEPS) $(RUST_SRC)
	maturin develop --release --quiet
	touch $@

demo: $(BUILD) ## the main job: record MT10, convert, train the small AML policy, evaluate it (runs/demo/)
	$(PY) -m abot demo

test: lint test-rust test-python wheel ## lint, cargo tests of the workspace, pytest, the wheel

test-quick: $(BUILD) ## pytest without the slow end-to-end tests
	$(PY) -m pytest -q -m "not slow"

test-rust:
	cargo test --workspace --profile release-test --exclude abot-py

test-python: $(BUILD)
	$(PY) -m pytest -q --durations=15

# The wheel users get, installed into an empty virtual environment (its dependencies, numpy and
# draccus, come from PyPI): the command must start, and a command whose extra is missing must say so.
WHEEL_CHECKED := target/wheel-venv/.checked
wheel: $(WHEEL_CHECKED) ## build the wheel and check it installs and runs in an empty venv

$(WHEEL_CHECKED): $(BUILD) $(shell find python -name '*.py' -o -name '*.pyi') README.md
	rm -rf target/wheels target/wheel-venv
	maturin build --release --quiet --interpreter $(PY) -o target/wheels
	python3 -m venv target/wheel-venv
	target/wheel-venv/bin/pip install -q --no-cache-dir target/wheels/abot-*.whl
	target/wheel-venv/bin/abot --help >/dev/null
	target/wheel-venv/bin/python -c "import abot, abot_core; print('abot', abot.__version__)"
	! target/wheel-venv/bin/abot convert libero:target/none --out target/x 2>target/wheel-err
	grep -q "pip install 'abot\[data\]'" target/wheel-err
	touch $@

bench: $(BUILD) ## peer benchmarks (Python) and criterion benches (Rust)
	$(PY) benches/bench_kinematics.py
	$(PY) benches/bench_fast.py
	$(PY) benches/bench_codec.py
	cargo bench -p abot-kinematics

lint: $(BUILD) ## rustfmt, clippy, ruff check and format, mypy, stubtest of the stubs
	cargo fmt --all --check
	cargo clippy --workspace --all-targets -- -D warnings
	ruff check python tests benches scripts
	ruff format --check python tests benches scripts
	$(PY) -m mypy
	$(PY) -m mypy.stubtest abot_core

FUZZ_SECONDS ?= 60
# New inputs go to fuzz/work (ignored); the committed corpus seeds the run and is what the tests
# replay. RUSTC_BOOTSTRAP lets cargo-fuzz's nightly flags through the stable toolchain.
fuzz: ## fuzz the URDF parser, FAST decode and spec parsing, FUZZ_SECONDS each (installs cargo-fuzz)
	command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked
	mkdir -p crates/abot-kinematics/fuzz/work crates/abot-codec/fuzz/work
	cd crates/abot-kinematics/fuzz && RUSTC_BOOTSTRAP=1 cargo fuzz run urdf_parse \
	    work corpus/urdf_parse -- -max_total_time=$(FUZZ_SECONDS)
	cd crates/abot-codec/fuzz && RUSTC_BOOTSTRAP=1 cargo fuzz run fast_decode \
	    work corpus/fast_decode -- -max_total_time=$(FUZZ_SECONDS)
	mkdir -p crates/abot-codec/fuzz/work-spec
	cd crates/abot-codec/fuzz && RUSTC_BOOTSTRAP=1 cargo fuzz run spec_parse \
	    work-spec corpus/spec_parse -- -max_total_time=$(FUZZ_SECONDS)

clean: ## remove build outputs and the virtual environment
	cargo clean
	rm -rf $(VENV)
