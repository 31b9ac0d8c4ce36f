# Newcomer commands: `make demo` (set up, then run the main job) and `make test`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
OUT ?= runs/demo

.PHONY: setup demo demo-embedded lint test test-all bench soak clean

$(BIN)/swarm: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first and pinned: anything else pulls a multi-GB CUDA build.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev]'
	touch $(BIN)/swarm

setup: $(BIN)/swarm

# The main job: a swarm exploring a small-preset map (embedded default: no router, no GPU).
demo: setup
	$(BIN)/swarm run --runtime $(or $(RUNTIME),embedded) --planner utility --agents 5 --preset small --difficulty 0.3 --seed 1 --out $(OUT)

# Lint and type check (configured in pyproject.toml), then the tests.
lint: setup
	$(BIN)/ruff check .
	$(BIN)/mypy

test: lint
	$(BIN)/python -m pytest -m "not soak" --timeout=600

# Soak (several minutes): 50 agent processes, 5000 lockstep ticks, RSS of every process sampled
# (bench/soak.py; the report is printed and written as JSON under pytest's tmp dir).
soak: setup
	$(BIN)/python -m pytest tests/swarm/test_soak.py -m soak --timeout=3600 -s

bench: setup
	$(BIN)/python bench/mapgen.py
	$(BIN)/python bench/fusion.py
	$(BIN)/python bench/embedded.py

clean:
	rm -rf runs .pytest_cache
