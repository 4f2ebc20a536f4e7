# The two commands of the README: `make demo` and `make test`. Both set themselves up.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MPLBACKEND := Agg

.PHONY: install demo demo-quick demo-rl test test-all lint format bench clean

install: $(STAMP)

$(STAMP): requirements.lock pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	# torch first and pinned, so nothing else can pull another (CUDA) build.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -r requirements.lock
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	@touch $(STAMP)

demo: install
	$(VENV)/bin/visuomotor demo --overwrite

demo-quick: install
	$(VENV)/bin/visuomotor demo --quick --overwrite

demo-rl: install
	$(VENV)/bin/visuomotor demo --pipeline spatial-rl

test: install
	$(PY) -m pytest -q -m "not slow"

test-all: install
	HYPOTHESIS_PROFILE=thorough $(PY) -m pytest -q

lint: install
	$(VENV)/bin/ruff check src tests benchmarks scripts
	$(VENV)/bin/ruff format --check src tests benchmarks scripts
	$(VENV)/bin/lint-imports
	$(VENV)/bin/mypy

format: install
	$(VENV)/bin/ruff format src tests benchmarks scripts
	$(VENV)/bin/ruff check --fix src tests benchmarks scripts

bench: install
	$(PY) benchmarks/bench_env.py
	$(PY) benchmarks/bench_encoders.py
	$(PY) benchmarks/bench_policy.py
	$(PY) benchmarks/bench_rl.py

clean:
	rm -rf $(VENV) runs .pytest_cache
