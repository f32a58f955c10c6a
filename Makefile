# Every target creates/uses .venv so a fresh clone needs nothing but Python 3.10+.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test lint format demo demo-quick bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch first, pinned: the CPU build lies on disk here; a bare `torch` pulls CUDA.
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[dev]'
	# openpi's client, for the remote-policy tests: --no-deps because its numpy<2 pin is stale (the
	# msgpack_numpy and websocket client it ships need only msgpack + websockets, ours already).
	$(BIN)/python -m pip install -q --no-deps 'openpi-client==0.1.2'
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest tests

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

demo: $(STAMP)
	$(BIN)/gevrm demo --out runs/demo

demo-quick: $(STAMP)
	$(BIN)/gevrm demo --quick --out runs/demo-quick

# The two *_learning benches take hours and need a dataset (--data / --out): they are run by hand.
bench: $(STAMP)
	for f in bench/bench_*.py; do case $$f in *_learning.py) continue;; esac; echo "== $$f"; $(BIN)/python $$f || exit 1; done

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
