# dCAP-JAX. `make train` and `make test` bootstrap .venv on a fresh clone (or when pyproject.toml changed).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.stamp

.PHONY: _deps train pretrain test lint eval bench bench-sim dataset montage params-table detection clean-venv

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
# uv resolves and installs the same wheels as pip in a quarter of the time (2-core CPU, 2026-12-22:
# 15 s against 65 s, identical `pip freeze`); pip stays the fallback where uv cannot be had.
	$(PY) -m pip install -q uv && $(MAKE) --no-print-directory _deps INSTALL='$(PY) -m uv pip install -q --python $(PY)' \
		|| $(MAKE) --no-print-directory _deps INSTALL='$(PY) -m pip install -q'
	touch $(STAMP)

# The project and its test tools; nuscenes-devkit pins numpy<2 (JAX needs 2): installed without
# deps, then its runtime needs.
INSTALL ?= $(PY) -m pip install -q
_deps:
	$(INSTALL) -e '.[dev]'
	$(INSTALL) --no-deps nuscenes-devkit==1.2.0
	$(INSTALL) pyquaternion shapely cachetools descartes fire pycocotools scikit-learn scipy parameterized

train: $(STAMP)
	$(PY) -m experiments.train

# The encoder pretrained on simulator depth, classes and camera poses (data/default_dense, generated
# when missing) -> runs/pretrain; train on it with --set pretrained_encoder=runs/pretrain.
pretrain: $(STAMP)
	$(PY) -m experiments.pretrain

RUN ?= runs/default
eval: $(STAMP)
	$(PY) -m experiments.eval --run $(RUN)

# Two pytest workers, one test file each at a time (module fixtures are built once): most of the
# suite is single-threaded XLA compilation, so both cores of a 2-core machine work.
TEST_WORKERS ?= 2
test: lint
	$(PY) -m pytest tests -n $(TEST_WORKERS) --dist loadfile

lint: $(STAMP)
	$(PY) -m ruff check .

DATA ?= data/default
PRESET ?= default
dataset: $(STAMP)
	$(PY) -m articulated_sim.dataset --preset $(PRESET) --out $(DATA)
	$(PY) -m articulated_sim.dataset stats $(DATA)

montage: $(STAMP)
	$(PY) -m articulated_sim.viz --out runs/montage

# Timing lives here, never in tests. Each script prints markdown rows with the machine and backend.
bench-sim: $(STAMP)
	$(PY) -m benchmarks.bench_physics
	$(PY) -m benchmarks.bench_render
	$(PY) -m benchmarks.bench_lidar

bench: bench-sim
	$(PY) -m benchmarks.bench_data
	$(PY) -m benchmarks.bench_model --preset tiny
	$(PY) -m benchmarks.bench_train

params-table: $(STAMP)
	$(PY) -m dcap_jax.params_table --preset full

detection: $(STAMP)
	$(PY) -m experiments.detection_table --data $(DATA) --split test --out runs/detection

clean-venv:
	rm -rf $(VENV)
