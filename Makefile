# The two entry points a newcomer needs: `make demo` and `make test`.
# Each creates (or reuses) .venv and installs the project into it first.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-all lint bench venv clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev]'
	@touch $(STAMP)

venv: $(STAMP)

# make demo QUICK=1: the same journey on fewer, smaller scenes (a few minutes); Ctrl-C stops it with one line
# and exit 130, and running it again continues (finished stages reused, training from its last checkpoint)
demo: $(STAMP)
	$(BIN)/python -m pipelines.demo $(if $(QUICK),--quick)

test: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

test-all: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf demo-out .pytest_cache
