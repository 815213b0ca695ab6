# dCAP-JAX. `make train` and `make test` bootstrap .venv on a fresh clone (or when pyproject.toml changed).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.stamp

.PHONY: train test eval bench bench-sim dataset montage clean-venv

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

train: $(STAMP)
	$(PY) -m experiments.train

RUN ?= runs/default
eval: $(STAMP)
	$(PY) -m experiments.eval --run $(RUN)

test: $(STAMP)
	$(PY) -m pytest tests

montage: $(STAMP)
	$(PY) -m articulated_sim.viz --out runs/montage

bench-sim: $(STAMP)
	$(PY) -m benchmarks.bench_sim

bench: $(STAMP)
	$(PY) -m benchmarks.run_all

clean-venv:
	rm -rf $(VENV)
