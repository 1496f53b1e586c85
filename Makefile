# One venv, installed by this file alone. torch is pinned (a CPU wheel of 2.13.0 is on disk).
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
export NUMBA_CACHE_DIR ?= $(CURDIR)/.numba_cache

.PHONY: install demo test bench clean socat

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[train,sim,test]'
	touch $(STAMP)

install: $(STAMP)

## The main job on its embedded default: US-101 replay -> runtime -> subscriber over loopback
## Zenoh (docs/demo.md). More: make demo DEMO_ARGS="--duration 300 --speed 2".
DEMO_ARGS ?=
demo: $(STAMP)
	$(BIN)/hit-edge demo $(DEMO_ARGS)

## socat makes the pty pair of the cross-process slcan test (tests/test_transports_can.py).
socat:
	command -v socat >/dev/null || (apt-get update -qq && apt-get install -y -qq socat)

## The whole test suite (what CI runs).
test: $(STAMP) socat
	$(BIN)/python -m pytest -q tests

## Benchmarks (speed targets live here, never in tests).
bench: $(STAMP)
	$(BIN)/python -m pytest -q benchmarks --benchmark-enable --benchmark-columns=median,iqr,ops

clean:
	rm -rf $(VENV) .numba_cache .pytest_cache
