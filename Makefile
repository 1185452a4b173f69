# histrackmap: `make install` then `make test`. `make build-global-maps` is the main job.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip

DATASET ?= demo
DATAROOT ?=
SPLIT ?= val
PREDICTOR ?=
CHECKPOINT ?=
PREDICTIONS ?=
TRACKER ?=
TRUST_PICKLE ?=
SCHEDULER ?=
CACHE ?= .cache/histrackmap
OUT ?= out/global-maps

.PHONY: install lint test demo-data train-demo build-global-maps build-city-maps benchmarks clean

install:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install torch==2.13.0
	$(PIP) install -r requirements.txt
	$(PIP) install --no-deps av2==0.3.6
	$(PIP) install --no-deps --no-build-isolation -e .
	$(PY) -m pipelines.checkenv
	$(PY) -m pipelines.jit_cache

# ruff and mypy with the settings of pyproject.toml (CI runs it before `make test`).
lint:
	$(PY) -m ruff check .
	$(PY) -m mypy --python-executable $(PY) --cache-dir .cache/mypy

test:
	$(PY) -m pytest -q -p no:cacheprovider

demo-data:
	$(PY) -m pipelines demo-data --cache $(CACHE)

# Train the tiny demo networks (nuScenes and AV2 rigs) on the demo train split, a cached train stage,
# and ship them in the package (histrackmap/model/weights/), where build-global-maps finds them.
train-demo:
	$(PY) -m pipelines train --dataset demo --cache $(CACHE) --threads 1 --ship

build-global-maps:
	$(PY) -m pipelines build-global-maps --dataset $(DATASET) --split $(SPLIT) --cache $(CACHE) --out $(OUT) \
	  $(if $(DATAROOT),--dataroot $(DATAROOT)) $(if $(PREDICTOR),--predictor $(PREDICTOR)) \
	  $(if $(CHECKPOINT),--checkpoint $(CHECKPOINT)) $(if $(PREDICTIONS),--predictions $(PREDICTIONS)) \
	  $(if $(TRACKER),--tracker $(TRACKER)) $(if $(TRUST_PICKLE),--trust-pickle) \
	  $(if $(SCHEDULER),--scheduler $(SCHEDULER))

# Fusion on streets driven many times: every demo scene of a location (nuScenes 12 train + 4 val,
# AV2's WDC logs) fused into one city map, with the simulate predictor (default noise) and the shipped
# networks; prints the table (city G-mAP / GlobalMapNet GAP by drive count, fused vs single scene).
build-city-maps:
	$(PY) benchmarks/city_fusion.py --cache $(CACHE) --out out/city-maps --json out/city-maps/city_fusion.json

benchmarks:
	for b in benchmarks/*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) .cache out
