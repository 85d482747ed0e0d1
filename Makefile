# stlsynth developer commands. Everything runs inside .venv, created on first use.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# OpenMP threads that spin-wait make small kernels ~70x slower on 2-core machines.
export OMP_WAIT_POLICY ?= passive

.PHONY: install test test-slow test-wheel bench bench-scenarios demo docs lint format clean

$(VENV)/.installed: pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[dev]'
	touch $@

install: $(VENV)/.installed

test: $(VENV)/.installed
	$(VENV)/bin/ruff check src tests benchmarks examples docs
	$(VENV)/bin/ruff format --check src tests benchmarks examples docs
	$(PY) -m pytest -m "not slow" -q

test-slow: $(VENV)/.installed
	$(PY) -m pytest -m slow -q || [ $$? -eq 5 ]  # exit 5: no test is marked slow yet

# The wheel in a fresh virtual environment outside the repository (one slow test).
test-wheel: $(VENV)/.installed
	$(PY) -m pytest -m slow -q tests/test_wheel.py

bench: $(VENV)/.installed
	$(PY) benchmarks/bench_robustness.py
	$(PY) benchmarks/bench_trajopt.py
	$(PY) benchmarks/bench_cluster.py
	$(PY) benchmarks/bench_sampling.py
	$(PY) benchmarks/bench_train.py
	$(PY) benchmarks/bench_runtime.py
	$(PY) benchmarks/bench_stlpy.py

bench-scenarios: $(VENV)/.installed
	$(PY) benchmarks/bench_scenarios.py

docs: $(VENV)/.installed
	$(VENV)/bin/mkdocs build --strict --quiet

demo: $(VENV)/.installed
	$(VENV)/bin/stlsynth run --config quick --out runs/quick

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check src tests benchmarks examples docs
	$(VENV)/bin/ruff format --check src tests benchmarks examples docs

format: $(VENV)/.installed
	$(VENV)/bin/ruff format src tests benchmarks examples docs
	$(VENV)/bin/ruff check --fix src tests benchmarks examples docs

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis site
