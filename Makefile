# forcetrace: `make demo` and `make test` are all the set-up a fresh machine needs.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast lint format bench clean browser-deps

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	-$(VENV)/bin/rerun analytics disable >/dev/null 2>&1
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/forcetrace demo

# Debian's chromium and playwright-core for the real-browser test (best effort: without them
# that one test is skipped, saying why).
browser-deps:
	@test -x /usr/bin/chromium || { command -v apt-get >/dev/null && \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) \
	  >/dev/null 2>&1; } || echo "chromium not installed: the browser test will be skipped"
	@test -d tests/browser/node_modules/playwright-core || \
	  (cd tests/browser && npm install --silent --no-audit --no-fund) || \
	  echo "playwright-core not installed: the browser test will be skipped"

# two workers (a test file to each) for everything in lockstep or without a clock, then the
# tests that run against the wall clock, alone on the machine; the browser's packages
# (downloads, mostly waiting on the network) install meanwhile, for the real-time tests only
test:
	@$(MAKE) --no-print-directory browser-deps > .browser-deps.log 2>&1 & \
	$(MAKE) --no-print-directory $(STAMP) && \
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check . && \
	$(PY) -m pytest -q -n 2 --dist loadfile -m "not realtime"; rc=$$?; \
	wait; cat .browser-deps.log; rm -f .browser-deps.log; exit $$rc
	$(PY) -m pytest -q -m realtime

# the pure cores and in-process Zenoh (no service spawned): a few minutes
test-fast: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest -q -m "not integration"

lint: $(STAMP)
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff format . && $(VENV)/bin/ruff check --fix .

bench: $(STAMP)
	$(PY) benchmarks/bench_builtins.py
	$(PY) benchmarks/bench_rates.py
	$(PY) benchmarks/bench_friction.py
	$(PY) benchmarks/bench_generator.py
	$(PY) benchmarks/bench_sim.py
	$(PY) benchmarks/bench_parts.py
	$(PY) benchmarks/bench_loop.py
	$(PY) benchmarks/bench_floor.py
	$(PY) benchmarks/bench_dashboard.py
	$(PY) benchmarks/bench_envelope.py
	$(PY) benchmarks/bench_speed.py
	$(PY) benchmarks/bench_faults.py
	$(PY) benchmarks/bench_sweep.py --points 20

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
