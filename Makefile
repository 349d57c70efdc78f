# clfnet: every command a user runs. `make test` sets itself up on a fresh machine.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: setup test lint demo data bench-labels bench-data clean

# The default dataset: the thesis's size (140,000 training + 10,000 validation samples).
SAMPLES ?= 150000
WORKERS ?= $(shell nproc)
DATA    ?= data/default.zarr

setup: $(STAMP)

# pip, not uv: pip finds the torch wheels kept on this platform's local disk.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

lint: $(STAMP)
	$(PY) -m ruff check clfnet tests
	$(PY) -m ruff format --check clfnet tests

bench-labels: $(STAMP)
	$(PY) -m clfnet.bench labels

bench-data: $(STAMP)
	$(PY) -m clfnet.bench data

# Generate (or resume) the default dataset; rerun after an interruption to continue.
data: $(STAMP)
	mkdir -p $(dir $(DATA))
	$(PY) -m clfnet generate --out $(DATA) --samples $(SAMPLES) --seed 0 --workers $(WORKERS)

# The main job on an embedded default: a small dataset, then its summary.
demo: $(STAMP)
	mkdir -p runs/demo
	$(PY) -m clfnet generate --out runs/demo/data.zarr --samples 64 --seed 0 --workers $(WORKERS)
	$(PY) -m clfnet info runs/demo/data.zarr
	$(PY) -m clfnet show runs/demo/data.zarr --index 0 --out runs/demo/sample0.png

clean:
	rm -rf $(VENV) .pytest_cache
