# The two commands a fresh machine needs (see README.md):
#   make main   set up .venv and run the main job (comparison report on the paper scenario + a small scaling sweep)
#   make test   set up .venv and run lint, the test suite and the benchmark pass
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: setup main test lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[test,dask]"
	touch $(STAMP)

setup: $(STAMP)

main: $(STAMP)
	$(BIN)/splam main

lint: $(STAMP)
	$(BIN)/ruff check hybrid baselines compare tests tools
	$(BIN)/mypy

# pytest exit code 5 means "no tests collected": that is a failure here, never a silent pass.
# --hypothesis-profile=ci: derandomized, no example database (tests/conftest.py).
HYPOTHESIS_PROFILE ?= ci
test: $(STAMP) lint
	$(BIN)/python -m pytest -q -p no:cacheprovider --hypothesis-profile=$(HYPOTHESIS_PROFILE) \
	    --ignore=tests/benchmarks tests; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: failing"; exit 1; fi; exit $$rc
	$(BIN)/python -m pytest -q -p no:cacheprovider --hypothesis-profile=$(HYPOTHESIS_PROFILE) \
	    tests/benchmarks --benchmark-enable \
	    --benchmark-min-rounds=3 --benchmark-max-time=0.5 --benchmark-warmup=off \
	    --benchmark-json=benchmark.json -m "benchmark and not slow"; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "no benchmarks collected: failing"; exit 1; fi; exit $$rc

bench: $(STAMP)
	$(BIN)/python -m pytest tests/benchmarks --benchmark-enable --benchmark-json=benchmark.json

clean:
	rm -rf $(VENV) .pytest_cache .benchmarks benchmark.json
