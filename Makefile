# Set-up and the two entry points the README promises. Works on a fresh clone.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup run test test-fast lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	# torch first and pinned, so nothing resolves a multi-GB CUDA build on a CPU machine.
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

# The main job: the whole EasyChauffeur pipeline on generated data (synth, ingest, IL bicycle and
# waypoints, embed, SNE sample, PPO, closed-loop evaluation with and without Ego-Shifting) in about
# 20 minutes on 2 CPU cores, ending in runs/quickstart/report.html. A re-run skips finished stages.
run: $(STAMP)
	$(BIN)/ecd quickstart --out runs/quickstart

# The whole suite (what CI runs); the 15 slowest tests are listed at the end. TEST_WORKERS processes
# (pytest-xdist), each test file on one of them so its module fixtures are built once, one torch thread
# each (subprocesses inherit OMP_NUM_THREADS): two fill this project's 2-core reference machine.
TEST_WORKERS ?= 2
test: $(STAMP)
	OMP_NUM_THREADS=1 $(BIN)/pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=15

# The quick tier while iterating (about a minute on 2 cores): no SUMO, no subprocesses, no worker processes,
# no test of a second or more.
test-fast: $(STAMP)
	$(BIN)/pytest -q -m "not slow" --durations=15

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

bench: $(STAMP)
	$(BIN)/ecd bench ingest --records 200 --workers 1,2

clean:
	rm -rf data/default data/store runs/quickstart
