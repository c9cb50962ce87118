# LaGS developer entry points. `make test` is what CI runs (.ci/run).
SHELL := /bin/bash
VENV ?= .venv
DATA_DIR ?= data/synthetic
PY := $(VENV)/bin/python
PYTEST_ARGS ?=

.PHONY: env test lint format data demo benchmark clean help device-bundle device-check

help:
	@echo "make env     build / update the pinned environment in $(VENV) (idempotent)"
	@echo "make test    make env + make lint + the whole pytest suite"
	@echo "make lint    ruff check + ruff format --check + codespell (what .pre-commit-config.yaml runs)"
	@echo "make format  ruff format + ruff check --fix"
	@echo "make data    write the small synthetic world to $(DATA_DIR) (seeded, ~15 s)"
	@echo "make demo    env + data + stage-1 and stage-2 training + tests of LaGS and Per-Frame, on CPU"
	@echo "make benchmark  make demo's pipeline for training seeds 0 and 1, tables with the spread"
	@echo "make device-bundle  wheels a bare GPU box lacks, into .device_bundle/ (needs the package index)"
	@echo "make device-check OUT=DIR  the GPU check on such a box (tools/device_check.sh, ~9 min)"

env:
	@VENV=$(VENV) bash tools/setup_env.sh

# The hooks of .pre-commit-config.yaml, over the whole tree (codespell: see .codespellrc).
lint: env
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/codespell

format: env
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

test: env lint
	CUDA_VISIBLE_DEVICES=$${CUDA_VISIBLE_DEVICES--1} $(PY) -m pytest $(PYTEST_ARGS)

data: env
	CUDA_VISIBLE_DEVICES=-1 $(PY) tools/create_synthetic_data.py --out $(DATA_DIR) --scenes 16 --frames 8 \
		--val-scenes 4 --seed 0 --grid 40 40 8 --range -8 -8 -1 8 8 2.2 --image-size 64 112 \
		--pedestrian-gap 8 20

demo: env
	@DATA_DIR=$(DATA_DIR) PYTHON=$(PY) bash tools/demo.sh

benchmark: env
	@DATA_DIR=$(DATA_DIR) PYTHON=$(PY) bash tools/benchmark_demo.sh

device-bundle:
	BUNDLE_LEAN=$${BUNDLE_LEAN-1} bash tools/prepare_device_bundle.sh $${BUNDLE_DIR:-.device_bundle}

device-check:
	bash tools/device_check.sh $${OUT:?set OUT=folder} $${BUNDLE_DIR:-.device_bundle}

clean:
	rm -rf build dist projects/LaGS/lags/.mim projects/LaGS/*.egg-info .pytest_cache work_dirs
