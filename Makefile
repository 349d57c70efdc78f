# clfnet: every command a user runs. `make test` sets itself up on a fresh machine.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: setup test lint demo data bench-labels bench-data clean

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

clean:
	rm -rf $(VENV) .pytest_cache
