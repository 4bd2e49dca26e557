# Quick start: `make demo` (set up and run the main job), `make test` (set up and run the suite).
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv demo run test bench clean agent

$(BIN)/python:
	@command -v $(PY) >/dev/null 2>&1 || { echo "need $(PY) on PATH (or make PY=python3)"; exit 1; }
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m service.demo

run: $(STAMP)
	$(BIN)/python -m service.run_all

# the robot agent (C99): host build against agent/fake, and the sanitized build the tests run
agent:
	$(MAKE) -C agent all asan

# two passes, one exit status: every test not marked serial on TEST_WORKERS pytest-xdist workers
# (one worker per test module), then the serial ones (real-time windows) alone; extra pytest
# options in PYTEST_ARGS (e.g. make test PYTEST_ARGS=--durations=20)
TEST_WORKERS ?= 3
# schemathesis's pytest plugin is unused (test_reliability_schema.py runs its CLI) and costs about a
# second of start-up in each pytest process (five in make test)
TEST_PLUGINS := -p no:schemathesis
PYTEST_ARGS ?=
test: $(STAMP) agent
	@a=0; b=0; \
	echo "== make test, pass 1 of 2: tests not marked serial, on $(TEST_WORKERS) pytest-xdist workers"; \
	$(BIN)/python -m pytest -q $(TEST_PLUGINS) -n $(TEST_WORKERS) --dist loadgroup --no-loadscope-reorder -m "not serial" $(PYTEST_ARGS) || a=$$?; \
	echo "== make test, pass 2 of 2: the tests marked serial (real-time windows), alone"; \
	$(BIN)/python -m pytest -q $(TEST_PLUGINS) -m serial $(PYTEST_ARGS) || b=$$?; \
	echo "make test: parallel pass exit $$a, serial pass exit $$b"; \
	[ $$a -eq 0 ] && [ $$b -eq 0 ]

bench: $(STAMP) agent
	$(BIN)/python -m pip install --quiet -e '.[dev,bench]'
	$(BIN)/python bench/bench_planners.py --out bench/results/planners.md
	$(BIN)/python bench/bench_zenoh_latency.py
	$(BIN)/python bench/bench_service.py
	$(BIN)/python bench/bench_paper_strategies.py
	$(BIN)/python bench/bench_tracking.py
	$(BIN)/python bench/bench_agent_latency.py
	$(BIN)/python bench/bench_dynamic.py --worlds 120 --out bench/results/dynamic.md
	$(BIN)/python bench/bench_recording.py
	$(BIN)/python bench/bench_limits.py

clean:
	$(MAKE) -C agent clean
	rm -rf $(VENV) build *.egg-info .pytest_cache .hypothesis
