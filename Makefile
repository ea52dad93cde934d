# kinofleet: `make demo` runs the main job on a built-in default, `make test` runs the tests.
# Both create (or reuse) .venv and install what they need: torch==2.13.0 first so pip takes the
# CPU wheel, then the project with its dev, ray and export extras (the Ray backend, ONNX export: their tests).
# pip byte-compiles what it installs: with PYTHONDONTWRITEBYTECODE set (as on these machines) nothing is
# compiled later, and every process the tests start would compile torch again (3.5 s -> 6.7 s an import)
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.kinofleet-installed

.PHONY: demo test lint bench install clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev,ray,export]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/kinofleet demo --out demo-out

# -n auto: one pytest-xdist worker per core; worksteal keeps both cores busy to the end; the 15
# slowest tests are listed (CI's log shows where the time went)
test: $(STAMP)
	$(VENV)/bin/ruff check src tests benchmarks
	$(VENV)/bin/python -m pytest -q -n auto --dist worksteal --durations=15

lint: $(STAMP)
	$(VENV)/bin/ruff check src tests benchmarks
	$(VENV)/bin/ruff format --check src tests benchmarks

# every benchmarks/bench_*.py with a run(); writes benchmarks/results.json (BENCH_ARGS=--quick: less work)
bench: $(STAMP)
	$(PY) -m benchmarks $(BENCH_ARGS)

clean:
	rm -rf $(VENV) demo-out .pytest_cache .ruff_cache
