# Installs by this file alone, at the versions in constraints.txt, into one venv (.venv; `make npu` adds .venv-npu).
#   make demo   the runtime (+ matplotlib for the demo's figure), then the demo
#   make test   everything (torch CPU, SUMO, test tools), then the tests (what CI runs)
#   make npu    the runtime model through TFLite int8 and Vela (its own venv, .venv-npu; docs/npu.md)
# torch is pinned to 2.13.0 (a CPU wheel); the numba cache goes to ~/.cache/hit-edge/numba
# (HIT_EDGE_CACHE_DIR or NUMBA_CACHE_DIR move it).
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
PIP     := $(BIN)/pip install -q -c constraints.txt
RUNTIME := $(VENV)/.installed-runtime
DEV     := $(VENV)/.installed-dev

.PHONY: install demo test bench lock clean socat npu

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

## what the demo needs: the runtime and matplotlib (pip install '.[plots]')
$(RUNTIME): pyproject.toml constraints.txt | $(BIN)/python
	$(PIP) -e '.[plots]'
	touch $@

## everything: training, SUMO, tests, fuzzing (pip install '.[dev]')
$(DEV): pyproject.toml constraints.txt | $(BIN)/python
	$(PIP) -e '.[dev]'
	touch $@ $(RUNTIME)

install: $(DEV)

## The main job on its embedded default: US-101 replay -> runtime -> subscriber over loopback
## Zenoh (docs/demo.md). More: make demo DEMO_ARGS="--duration 300 --speed 2".
DEMO_ARGS ?=
demo: $(RUNTIME)
	$(BIN)/hit-edge demo $(DEMO_ARGS)

## socat makes the pty pair of the cross-process slcan test (tests/test_transports_can.py).
socat:
	command -v socat >/dev/null || (apt-get update -qq && apt-get install -y -qq socat)

## The layer contract (pyproject.toml [tool.importlinter]), then the whole test suite (what CI runs).
test: $(DEV) socat
	$(BIN)/lint-imports --no-cache --no-logo
	$(BIN)/python -m pytest -q tests

## Benchmarks (speed targets live here, never in tests).
bench: $(DEV)
	$(BIN)/python -m pytest -q benchmarks --benchmark-enable --benchmark-columns=median,iqr,ops

## Refresh constraints.txt: newest releases pyproject.toml admits, resolved in a fresh venv.
lock:
	rm -rf .lock-venv && $(PY) -m venv .lock-venv
	.lock-venv/bin/pip install -q --upgrade pip
	.lock-venv/bin/pip install -q -e '.[dev]'
	{ sed -n '1,3p' constraints.txt; .lock-venv/bin/pip freeze --exclude-editable \
	  | sed 's/^torch==\([0-9.]*\)+cpu/torch==\1/'; } > constraints.txt.new
	mv constraints.txt.new constraints.txt && rm -rf .lock-venv
	@echo "constraints.txt refreshed: git diff constraints.txt, then make test and make bench"

## The runtime model on an Ethos-U NPU (docs/npu.md): a static NPU-friendly ONNX, a full-integer int8
## TFLite (representative data: train-split windows), Vela for ethos-u65-256 and ethos-u85-256, the
## integer TFLite's accuracy (LiteRT) on the validation windows. The converters live in their own venv
## (.venv-npu, npu/requirements.txt, ~2 GiB, ~1-2 min to install); artefacts in build/npu (git-ignored).
NPU_VENV := .venv-npu
NPU_WORK ?= build/npu
NPU_CKPT := hit/weights/hit-s-scene-strided-p25.pt
$(NPU_VENV)/.installed: npu/requirements.txt
	$(PY) -m venv $(NPU_VENV)
	$(NPU_VENV)/bin/pip install -q --upgrade pip
	$(NPU_VENV)/bin/pip install -q --no-deps -r npu/requirements.txt
	touch $@

npu: $(DEV) $(NPU_VENV)/.installed
	@for f in runs/train/w-sim-train.npz runs/train/w-sim-val.npz runs/train/w-us101.npz; do \
	    [ -s $$f ] || { PREP_ONLY=1 bash scripts/train_all.sh runs/train && break; }; done
	$(BIN)/python -m quant.npu_graph $(NPU_CKPT) $(NPU_WORK)/hit-npu-b32.onnx
	$(BIN)/python -m quant.npu_data $(NPU_WORK) --checkpoint $(NPU_CKPT)
	PYTHONPATH=$(CURDIR) $(NPU_VENV)/bin/python -m quant.npu_compile $(NPU_WORK)
	$(BIN)/python -m quant.npu_report $(NPU_WORK) --out docs/npu.md

clean:
	rm -rf $(VENV) .pytest_cache
