# Every target that runs code first makes sure .venv exists and holds the project.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# pytest-xdist workers: most of the suite's time is XLA compiling, one core per program, so
# two workers keep both cores of a small machine busy (docs/testing.md, "Where the time goes").
TEST_WORKERS ?= 2
# How many of the slowest tests the session lists at its end (0: every one); e.g. `make test DURATIONS=0`.
DURATIONS ?= 25

.PHONY: demo test check lint install lock clean bench-deps

$(STAMP): pyproject.toml constraints.txt
	test -d $(VENV) || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -c constraints.txt -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/decadqn train --mode local --config configs/smoke/demo_smax_3m.yaml
	@# The run just made: its greedy policy drawn (the GIF's path is the last line).
	$(BIN)/decadqn render "$$(ls -td runs/*-local-*/ | head -1)"

test: $(STAMP) check-prometheus
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder --durations=$(DURATIONS) tests

# The edit-test loop (a few minutes): lint, then every test that needs no Ray, no other
# process of the project, no Prometheus, no network namespaces and no learning run, i.e.
# pure Python and in-process JAX. A selection by markers (pyproject.toml), not a list.
CHECK_MARKERS := not (ray or subprocess or prometheus or netns or learning or slow)
check: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder -m "$(CHECK_MARKERS)" tests

# What benchmarks/vs_jaxmarl.py needs to run JaxMARL's own QLearning scripts beside ours.
bench-deps: $(STAMP)
	$(BIN)/pip install -q -c constraints.txt -e '.[jaxmarl-bench]'

lint: $(STAMP)
	$(BIN)/ruff check .

lock:
	$(BIN)/pip freeze --exclude-editable | grep -v '^-e' > constraints.txt

clean:
	rm -rf $(VENV) runs .pytest_cache

# The Prometheus server the observability integration tests scrape with (Debian's package).
# `make test` installs it when it can (root, apt-get); otherwise it says what to run and the
# suite reports the tests that need it as NOT RUN in its summary.
.PHONY: prometheus check-prometheus
prometheus:
	@command -v prometheus >/dev/null && echo "prometheus: $$(command -v prometheus)" && exit 0; \
	if [ "$$(id -u)" != 0 ]; then echo "make prometheus: installing Debian's prometheus package needs root: run 'sudo make prometheus' (or 'sudo apt-get install prometheus')" >&2; exit 1; fi; \
	if ! command -v apt-get >/dev/null; then echo "make prometheus: no apt-get here: install a Prometheus server (2.x) so that 'prometheus' is on PATH" >&2; exit 1; fi; \
	apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq prometheus

check-prometheus:
	@command -v prometheus >/dev/null || $(MAKE) --no-print-directory prometheus || \
	echo "make test: continuing without a Prometheus server; the tests that need it will be reported as NOT RUN" >&2
